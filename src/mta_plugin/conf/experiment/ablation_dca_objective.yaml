# @package _global_
# Paper ablation: DCA objective ∈ {clip, mse, cosine}.
#   mta-train -m experiment=ablation_dca_objective
defaults:
  - demo
task_name: ablation_dca_objective
hydra:
  sweeper:
    params:
      mta.dca.objective: clip,mse,cosine
