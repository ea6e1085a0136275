# @package _global_
# Paper ablation: baseline / BLA only / DCA only / both.
#   mta-train -m experiment=ablation_heads
defaults:
  - demo
task_name: ablation_heads
hydra:
  sweeper:
    params:
      mta: disabled,bla_only,dca_only,default
