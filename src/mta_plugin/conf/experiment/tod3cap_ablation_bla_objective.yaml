# @package _global_
# Paper ablation at paper scale on real data: BLA objective CLIP / MSE / Cos, BLA alone
# (paper C@0.5: 110.6 / 111.9 / 110.3; its MSE row is the +BLA row).
#   NUSCENES_ROOT=/data/nuscenes mta-train -m experiment=tod3cap_ablation_bla_objective model.stack.llm_path=/models/Llama-3.2-1B
defaults:
  - tod3cap
  - override /mta: bla_only
task_name: tod3cap_ablation_bla_objective
hydra:
  sweeper:
    params:
      mta.bla.objective: mse,cosine,clip
