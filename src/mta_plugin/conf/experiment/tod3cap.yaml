# @package _global_
# The paper's setting on real nuScenes + TOD3Cap: 10 epochs, lr 2e-4, (α, β, λ1, λ2) = (10, 1, 1, 1e-2).
#   NUSCENES_ROOT=/data/nuscenes mta-train experiment=tod3cap model.stack.llm_path=/models/Llama-3.2-1B
defaults:
  - override /model: reference_paper
  - override /data: tod3cap
  - override /trainer: gpu
task_name: tod3cap
loss_weights: {det: 10.0, lm: 1.0}
optimizer: {lr: 2.0e-4, weight_decay: 0.01, scheduler: cosine, warmup_steps: 500}
mta:
  bla: {weight: 1.0, layer: 4}
  dca: {weight: 0.01}
trainer:
  max_epochs: 10
