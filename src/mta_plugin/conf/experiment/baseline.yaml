# @package _global_
# The demo without MTA: identical except for the alignment losses.
#   mta-train experiment=baseline
defaults:
  - demo
  - override /mta: disabled
task_name: baseline
