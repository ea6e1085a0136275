# @package _global_
# The paper's scale on real nuScenes + TOD3Cap: 10 epochs, lr 2e-4, (α, β, λ1, λ2) = (10, 1, 1, 1e-2), ℓ = 4,
# BLA targets from a frozen CLIP text tower (the paper's), DCA negatives gathered across GPUs.
# `experiment=tod3cap` and every `tod3cap_*` experiment run at this scale; `scale=paper` puts any experiment on it.
defaults:
  - override /model: reference_paper
  - override /data: tod3cap
  - override /trainer: gpu
loss_weights: {det: 10.0, lm: 1.0}
optimizer: {lr: 2.0e-4, weight_decay: 0.01, scheduler: cosine, warmup_steps: 500}
model:
  # Stage 2 of TOD3Cap starts the detector from stage 1 and the captioner fresh (stage 1 never trains it).
  init_from_modules: [stack.img_backbone, stack.pts_bbox_head]
mta:
  text_encoder:
    kind: hf_clip
    # From the override or $MTA_CLIP_TEXT; a clear error naming both when neither is given (MTA on only).
    name_or_path: ${mta_text_path:MTA_CLIP_TEXT}
  bla: {weight: 1.0, layer: 4}
  # gather_distributed: at one sample per GPU a step has at most 8 captioned objects, so without gathering
  # the CLIP loss sees at most 7 negatives; gathered, 8 x world_size - 1. Measured on synthetic pairs
  # (benchmarks/bench_dca_negatives.py, docs/experiments.md): held-out retrieval improves with the negatives.
  dca: {weight: 0.01, gather_distributed: true}
  # TOD3Cap's fallback caption ("The object is ignored") is left out of BLA and DCA by conf/mta/default.yaml's
  # exclude_captions (counted, logged as train/mta/excluded_captions).
trainer:
  max_epochs: 10
