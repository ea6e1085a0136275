# @package _global_
# The evidence: {baseline, MTA} x 3 seeds on the demo (synthetic data), then a paired summary.
#   mta-train -m experiment=compare hydra.sweep.dir=multirun/compare
#   mta-compare multirun/compare        # summary.md, summary.csv, summary.png (mean ± std, paired diff, bootstrap CI)
# Arms are told apart by their `mta=` override and paired by `seed=`; add seeds with seed=0,1,2,3,4.
defaults:
  - demo
task_name: compare
hydra:
  sweeper:
    params:
      mta: disabled,default
      seed: 0,1,2
