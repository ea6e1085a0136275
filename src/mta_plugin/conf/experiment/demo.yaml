# @package _global_
# The demo: MTA (BLA + DCA) on the reference stack with synthetic data; 2 CPU cores, < 10 minutes.
#   mta-train experiment=demo
defaults:
  - override /mta: default
  - override /model: reference_demo
  - override /data: synthetic
  - override /trainer: cpu
task_name: demo
trainer:
  max_epochs: 3
