# @package _global_
# TOD3Cap's stage 1: the detector alone (β = 0: no LM loss, MTA off), 24 epochs as BEVFormer / TOD3Cap.
# The caption head runs but receives no gradient (its weights only see AdamW's weight decay), which is why
# stage 2 (`experiment=tod3cap model.init_from=...`) loads only the detector modules from this checkpoint.
#   NUSCENES_ROOT=/data/nuscenes mta-train experiment=tod3cap_stage1
#   NUSCENES_ROOT=/data/nuscenes mta-train experiment=tod3cap model.init_from=outputs/tod3cap_stage1/<run>/checkpoints/last.ckpt
defaults:
  - tod3cap
  - override /mta: disabled
task_name: tod3cap_stage1
loss_weights: {det: 10.0, lm: 0.0}
trainer:
  max_epochs: 24
