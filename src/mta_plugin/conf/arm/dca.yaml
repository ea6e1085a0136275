# @package _global_
# DCA alone at the paper's λ2 = 1e-2.
defaults:
  - override /mta: dca_only
