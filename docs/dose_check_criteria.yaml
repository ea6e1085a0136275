# The dose check of the positive control (docs/evaluating_mta.md, "The dose check"), fixed before its first run.
# Hypothesis from the sweep: BLA fails on the captions because the colour is too small a share of its target
# (R² 0.21 of the MiniLM embedding); with the colour word alone (R² 1.00) it teaches the colour. The arm
# bla_colour_caption aligns with "red. A red parked car ...", where the colour explains R² 0.51 (measured before
# any run). If the target's colour share is what BLA lacked, this arm must teach the colour and make it stand out
# in q_l; if it does not, the share alone is not the explanation.
# Read beside it, not rules (the sweep's runs of seeds 0-3 predate the share readout; tools/salience_table.py reads
# theirs from the checkpoints): its forced accuracy is expected between bla's and bla_ideal's, and its share of
# q_l's variance above the baseline's in every pair, by at least 0.005.
#   mta-compare <runs> --baseline arm=baseline --criteria docs/dose_check_criteria.yaml --allow-unpaired
description: dose check of BLA's target, thresholds fixed before its runs (6 seeds, paired with the sweep's baseline)
baseline: arm=baseline
rules:
  - name: BLA on colour-first captions teaches the colour (forced choice)
    arm: arm=bla_colour_caption
    metric: colour/forced_accuracy
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
