# @package _global_
# Paper ablation: DCA objective ∈ {clip, mse, cosine}, DCA alone (as the paper runs it: its CLIP row is the +DCA row).
#   mta-train -m experiment=ablation_dca_objective
defaults:
  - demo
  - override /mta: dca_only
task_name: ablation_dca_objective
hydra:
  sweeper:
    params:
      mta.dca.objective: clip,mse,cosine
