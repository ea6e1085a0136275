# @package _global_
# Paper ablation at paper scale on real data: TOD3Cap / +BLA / +DCA / MTA (paper C@0.5: 108.7 / 111.9 / 113.6 / 118.7).
#   NUSCENES_ROOT=/data/nuscenes mta-train -m experiment=tod3cap_ablation_heads model.stack.llm_path=/models/Llama-3.2-1B
# The demo's `ablation_heads` at the paper's scale (conf/scale/paper.yaml); nothing else differs.
defaults:
  - ablation_heads
  - override /scale: paper
task_name: tod3cap_ablation_heads
