# @package _global_
# The paper's TOD3Cap row: experiment=tod3cap with MTA off, everything else equal (data, model, optimizer,
# epochs, seed). No text encoder is needed: $MTA_CLIP_TEXT is not read when MTA is off.
#   NUSCENES_ROOT=/data/nuscenes mta-train experiment=tod3cap_baseline model.stack.llm_path=/models/Llama-3.2-1B
# The demo's `baseline` at the paper's scale (conf/scale/paper.yaml); nothing else differs.
defaults:
  - baseline
  - override /scale: paper
task_name: tod3cap_baseline
