# @package _global_
# The demo's scale: the reference stack at demo size on synthetic data, 5 epochs on 2 CPU cores (< 10 minutes).
# Every experiment runs at this scale unless it says `override /scale: paper` (or the command line says scale=paper).
defaults:
  - override /model: reference_demo
  - override /data: synthetic
  - override /trainer: cpu
optimizer: {lr: 1.0e-3, weight_decay: 0.01, scheduler: cosine, warmup_steps: 20}
trainer:
  max_epochs: 5
  # No validation during fit: evaluate.after_fit scores the final model on val once.
  check_val_every_n_epoch: 1000
