# @package _global_
# The evidence: {baseline, BLA only, DCA only, MTA} x 5 seeds on the demo, then a paired summary with the
# noise floor (the baseline's own spread over seeds).
#   mta-train -m experiment=compare hydra.sweep.dir=multirun/compare
#   mta-compare multirun/compare        # summary.md / .csv / .png: mean ± std, noise floor, paired diff + CI
# Arms are told apart by their `mta=` override and paired by `seed=`; the arms differ only in the MTA loss
# (same data order, initialisation and clipping: with λ1 = λ2 = 0 the stack trains bitwise as the baseline).
# One torch thread per run: the thread count changes how reductions round. Runs are independent, so two
# sweeps over disjoint seeds can share one sweep dir (each run's folder is named by its overrides):
#   mta-train -m experiment=compare seed=0,1,2 hydra.sweep.dir=multirun/compare &
#   mta-train -m experiment=compare seed=3,4 hydra.sweep.dir=multirun/compare
# Shortened from the demo's 5 epochs to 3 (480 steps) so the 20 runs fit about an hour on 2 CPU cores; say so
# when you report its numbers.
defaults:
  - demo
task_name: compare
torch_threads: 1
trainer:
  max_epochs: 3
hydra:
  sweep:
    subdir: mta=${hydra:runtime.choices.mta},seed=${seed}
  sweeper:
    params:
      mta: disabled,bla_only,dca_only,default
      seed: 0,1,2,3,4
