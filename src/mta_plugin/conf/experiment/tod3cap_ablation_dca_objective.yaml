# @package _global_
# Paper ablation at paper scale on real data: DCA objective CLIP / MSE / Cos, DCA alone
# (paper C@0.5: 113.6 / 112.4 / 113.1; its CLIP row is the +DCA row).
#   NUSCENES_ROOT=/data/nuscenes mta-train -m experiment=tod3cap_ablation_dca_objective model.stack.llm_path=/models/Llama-3.2-1B
# The demo's `ablation_dca_objective` at the paper's scale (conf/scale/paper.yaml); nothing else differs.
defaults:
  - ablation_dca_objective
  - override /scale: paper
task_name: tod3cap_ablation_dca_objective
