# @package _global_
# The demo: MTA (BLA + DCA) on the reference stack with synthetic data (conf/scale/demo.yaml); 2 CPU cores,
# < 10 minutes.
#   mta-train experiment=demo
defaults:
  - override /mta: default
  - override /scale: demo
task_name: demo
