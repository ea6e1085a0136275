# @package _global_
# No MTA: the bare stack (λ = 0 is bitwise this run).
defaults:
  - override /mta: disabled
