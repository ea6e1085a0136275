# @package _global_
# The demo's MTA (BLA + DCA) at the paper's scale on real nuScenes + TOD3Cap (conf/scale/paper.yaml: 10 epochs,
# lr 2e-4, (α, β, λ1, λ2) = (10, 1, 1, 1e-2), ℓ = 4, a frozen CLIP text tower, DCA negatives gathered across GPUs).
#   export MTA_CLIP_TEXT=/models/clip-vit-base-patch32      # or mta.text_encoder.name_or_path=/models/...
#   NUSCENES_ROOT=/data/nuscenes mta-train experiment=tod3cap model.stack.llm_path=/models/Llama-3.2-1B
# TOD3Cap's two-stage recipe: first `experiment=tod3cap_stage1` (detector only), then this experiment with
#   model.init_from=<stage-1 run>/checkpoints/last.ckpt   (loads the detector's weights, see init_from_modules)
defaults:
  - demo
  - override /scale: paper
task_name: tod3cap
