# @package _global_
# Dose check (after the sweep, docs/evaluating_mta.md "The dose check"): BLA on "red. A red parked car ...", the
# caption with its colour word put first, so that the colour explains R² 0.51 of the MiniLM target (0.21 for the
# caption alone, 1.00 for the colour word alone: bla_ideal). Not in the committed 9-arm sweep.
defaults:
  - override /mta: bla_only
model:
  bla_targets: colour_and_caption
