# @package _global_
# Paper ablation at paper scale on real data: BLA layer ℓ ∈ {1, 4, 8}, BLA alone (paper C@0.5: 111.2 / 111.9 / 107.7).
#   NUSCENES_ROOT=/data/nuscenes mta-train -m experiment=tod3cap_ablation_layer model.stack.llm_path=/models/Llama-3.2-1B
defaults:
  - tod3cap
  - override /mta: bla_only
task_name: tod3cap_ablation_layer
hydra:
  sweeper:
    params:
      mta.bla.layer: 1,4,8
