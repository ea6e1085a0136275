# @package _global_
# MTA as the paper trains it: BLA (λ1 = 1) + DCA (λ2 = 1e-2).
defaults:
  - override /mta: default
