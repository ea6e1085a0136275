# @package _global_
# Paper ablation at paper scale on real data: BLA objective CLIP / MSE / Cos, BLA alone
# (paper C@0.5: 110.6 / 111.9 / 110.3; its MSE row is the +BLA row).
#   NUSCENES_ROOT=/data/nuscenes mta-train -m experiment=tod3cap_ablation_bla_objective model.stack.llm_path=/models/Llama-3.2-1B
# The demo's `ablation_bla_objective` at the paper's scale (conf/scale/paper.yaml); nothing else differs.
defaults:
  - ablation_bla_objective
  - override /scale: paper
task_name: tod3cap_ablation_bla_objective
