# Success criteria of the positive control (docs/evaluating_mta.md, "The positive control"), fixed before the
# sweep's first result; read by `mta-compare <sweep> --baseline arm=baseline --criteria docs/positive_control_criteria.yaml`.
# Every rule compares an arm with the baseline, paired by seed, on the val split's readouts (results.json):
#   colour/forced_accuracy  teacher-forced at the colour word of each GT caption, the colour the captioner ranks
#                           first among the 4 (chance 0.25): the primary readout of BLA (a per-fact readout, no
#                           sampling noise)
#   colour/accuracy         the colour named by the caption generated from the GT box (chance 0.25)
#   colour/probe_accuracy   a linear probe of the colour on q_l (BLA's tap), two folds by scene (chance 0.25)
#   agreement/subset_caption_follows_detector   on the look-alike classes (truck, construction vehicle), the share of
#                           matched detections whose caption names the detection's class: what DCA acts on
# A rule PASSes when all its checks hold: the mean paired difference at least min_diff, the exact sign-flip p at
# most max_p (at 6 pairs the smallest p is 2/64 = 0.031), and every pair on the rule's side. Negative controls
# (expect: fail) PASS when the same checks do NOT hold.
description: positive control of MTA, thresholds fixed before the sweep (6 seeds per arm)
baseline: arm=baseline
rules:
  # --- the setting can show an effect at all -------------------------------------------------------------------
  - name: the oracle (colour handed to the captioner) makes it say the colour
    arm: arm=oracle
    metric: colour/forced_accuracy
    min_diff: 0.20
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
  - name: plumbing - BLA with an ideal target puts the colour into q_l
    arm: arm=bla_ideal
    metric: colour/probe_accuracy
    min_diff: 0.10
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
  - name: plumbing - BLA with an ideal target makes the captioner say the colour
    arm: arm=bla_ideal
    metric: colour/forced_accuracy
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
  # --- the mechanism: BLA on the real captions ------------------------------------------------------------------
  - name: BLA teaches the colour (forced choice)
    arm: arm=bla
    metric: colour/forced_accuracy
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
  - name: BLA teaches the colour (generated captions)
    arm: arm=bla
    metric: colour/accuracy
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
  - name: BLA puts the colour into q_l
    arm: arm=bla
    metric: colour/probe_accuracy
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
  - name: MTA (BLA + DCA) teaches the colour (forced choice)
    arm: arm=mta
    metric: colour/forced_accuracy
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
  # --- negative controls: the same rule must not pass -----------------------------------------------------------
  - name: negative control - targets permuted across objects must not teach the colour
    arm: arm=bla_permuted
    metric: colour/forced_accuracy
    expect: fail
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
  - name: negative control - targets without the colour word must not teach the colour
    arm: arm=bla_no_colour
    metric: colour/forced_accuracy
    expect: fail
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
  # --- DCA: does the caption follow the detector on the look-alike pair? --------------------------------------
  - name: DCA at the paper's λ2 aligns captions with detections on the look-alikes
    arm: arm=dca
    metric: agreement/subset_caption_follows_detector
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
  - name: DCA at the balanced λ2 aligns captions with detections on the look-alikes
    arm: arm=dca_balanced
    metric: agreement/subset_caption_follows_detector
    min_diff: 0.05
    max_p: 0.05
    all_pairs: positive
    min_pairs: 6
