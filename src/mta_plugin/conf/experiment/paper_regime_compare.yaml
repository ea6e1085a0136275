# @package _global_
# The protocol of docs/evaluating_mta.md in the paper's regime: {baseline, BLA only, DCA only, MTA} x 5 seeds on
# the shared stage-0 LM and stage-1 detector, then a paired summary with the noise floor.
#   mta-train -m experiment=paper_regime_compare hydra.sweep.dir=multirun/paper_regime
#   mta-compare multirun/paper_regime
# Two processes over disjoint seeds can share the sweep dir (the first builds the stages, the other waits on the
# stage lock):
#   mta-train -m experiment=paper_regime_compare seed=0,1,2 hydra.sweep.dir=multirun/paper_regime &
#   mta-train -m experiment=paper_regime_compare seed=3,4 hydra.sweep.dir=multirun/paper_regime
defaults:
  - paper_regime
task_name: paper_regime_compare
torch_threads: 1
hydra:
  sweep:
    subdir: mta=${hydra:runtime.choices.mta},seed=${seed}
  sweeper:
    params:
      mta: disabled,bla_only,dca_only,default
      seed: 0,1,2,3,4
