# @package _global_
# Negative control: BLA with each object's target taken from another object of the step (a derangement per step).
defaults:
  - override /mta: bla_only
mta:
  bla:
    control: permuted_targets
