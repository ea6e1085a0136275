# @package _global_
# The demo: MTA (BLA + DCA) on the reference stack with synthetic data; 2 CPU cores, < 10 minutes.
#   mta-train experiment=demo
defaults:
  - override /mta: default
  - override /model: reference_demo
  - override /data: synthetic
  - override /trainer: cpu
task_name: demo
optimizer: {lr: 1.0e-3, weight_decay: 0.01, scheduler: cosine, warmup_steps: 20}
trainer:
  max_epochs: 5
  # No validation during fit: evaluate.after_fit scores the final model on val once.
  check_val_every_n_epoch: 1000
