# @package _global_
# Paper ablation: BLA objective ∈ {mse, cosine, clip}.
#   mta-train -m experiment=ablation_bla_objective
defaults:
  - demo
task_name: ablation_bla_objective
hydra:
  sweeper:
    params:
      mta.bla.objective: mse,cosine,clip
