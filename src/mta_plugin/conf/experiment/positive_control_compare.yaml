# @package _global_
# The positive control's sweep (docs/evaluating_mta.md, "The positive control"): 9 arms x 6 seeds on the painted data
# in the paper's regime, the stages (stage-0 LM, stage-1 detector) built once with seed 0 and shared by every run.
#   mta-train -m experiment=positive_control_compare hydra.sweep.dir=multirun/positive_control
#   mta-compare multirun/positive_control --baseline arm=baseline --criteria docs/positive_control_criteria.yaml
# Re-run the same command to resume: finished runs are skipped, unfinished ones redone (docs/resuming_a_sweep.md).
# Two processes over disjoint seeds can share the sweep dir:
#   mta-train -m experiment=positive_control_compare seed=0,1,2 hydra.sweep.dir=multirun/positive_control &
#   mta-train -m experiment=positive_control_compare seed=3,4,5 hydra.sweep.dir=multirun/positive_control
# Arms (conf/arm/): baseline (no MTA), mta (BLA + DCA, the paper's λ), bla, dca (λ2 = 1e-2), dca_balanced (λ2 fixed
# in advance so that λ2 · L_DCA(start) ≈ L_LM(start)), the negative controls bla_permuted and bla_no_colour, the
# plumbing check bla_ideal and the oracle. bla with mta.bla.control=stop_gradient is bitwise the baseline (a test,
# tests/foreign/test_controlled_arms_foreign.py), not an arm.
defaults:
  - positive_control
task_name: positive_control_compare
torch_threads: 1
hydra:
  sweep:
    subdir: arm=${hydra:runtime.choices.arm},seed=${seed}
  sweeper:
    params:  # seed first: the sweep runs every arm of seed 0, then of seed 1, ... so a partial sweep holds pairs
      seed: 0,1,2,3,4,5
      arm: baseline,mta,bla,dca,dca_balanced,bla_permuted,bla_no_colour,bla_ideal,oracle
