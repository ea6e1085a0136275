# @package _global_
# Paper ablation: BLA objective ∈ {mse, cosine, clip}, BLA alone (as the paper runs it: its MSE row is the +BLA row).
#   mta-train -m experiment=ablation_bla_objective
defaults:
  - demo
  - override /mta: bla_only
task_name: ablation_bla_objective
hydra:
  sweeper:
    params:
      mta.bla.objective: mse,cosine,clip
