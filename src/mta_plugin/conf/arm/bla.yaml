# @package _global_
# BLA alone (λ1 = 1).
defaults:
  - override /mta: bla_only
