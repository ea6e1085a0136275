# @package _global_
# Paper ablation: BLA layer ℓ ∈ {1, 4, 8} (paper C@0.5: 111.2 / 111.9 / 107.7), BLA only.
#   mta-train -m experiment=ablation_layer
defaults:
  - demo
  - override /mta: bla_only
task_name: ablation_layer
hydra:
  sweeper:
    params:
      mta.bla.layer: 1,4,8
