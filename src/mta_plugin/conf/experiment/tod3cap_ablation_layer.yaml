# @package _global_
# Paper ablation at paper scale on real data: BLA layer ℓ ∈ {1, 4, 8}, BLA alone (paper C@0.5: 111.2 / 111.9 / 107.7).
#   NUSCENES_ROOT=/data/nuscenes mta-train -m experiment=tod3cap_ablation_layer model.stack.llm_path=/models/Llama-3.2-1B
# The demo's `ablation_layer` at the paper's scale (conf/scale/paper.yaml); nothing else differs.
defaults:
  - ablation_layer
  - override /scale: paper
task_name: tod3cap_ablation_layer
