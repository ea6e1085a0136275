# @package _global_
# The positive control of MTA (docs/evaluating_mta.md, "The positive control"): painted synthetic data, where each
# object's paint colour (4 colours, drawn independently of class, place and motion) shows in the cameras and is
# named in its caption, but is in no box code; truck and construction vehicle share one size and motion and differ
# only by the trim along their sides. A detector from its own stage-1 run (TOD3Cap's recipe), BLA targets from
# MiniLM. Calibrated on 2026-12-24 on the baseline and the oracle alone, before any MTA arm ran (docs/evaluating_mta.md,
# "Calibration record"): the baseline names the colour 0.380 of the time (chance 0.25; the window 0.35-0.60), the
# oracle 1.000. The LM here is the demo's (in-code Llama, embeddings and lm_head trained): the caption-pretrained
# frozen LM of paper_regime did not say the colour even when handed it (the oracle), whichever way the visual
# tokens reached it.
#   mta-train experiment=positive_control                        # MTA (BLA + DCA), one arm
#   mta-train experiment=positive_control arm=baseline           # the same run without MTA (arms: conf/arm/)
# Readouts in results.json: colour/* (colour named in the GT-box captions, teacher-forced at the colour word, linear
# probe on BLA's q_ℓ) and agreement/* (does a matched detection's caption name the detection's class).
# The object token adds the lift's features at the box centre and the cameras' first-stage image features at its
# projection (model.stack.object_token=box+lift+image, not in TOD3Cap): with TOD3Cap's token alone the strided BEV
# tokens keep one BEV cell in 64, the BEV itself carries no colour, and the lift's 3.2 m cells keep too little of it
# (its probe 0.53, the first-stage image features' 0.82) for the captions to leave chance; the lift carries the
# class (with the image features alone the captioner named every object a car).
defaults:
  - paper_regime
  - /arm: mta
task_name: positive_control
data:
  data_root: ${oc.env:MTA_DATA_ROOT,data/synthetic_painted_${.generate_if_missing.num_scenes}x${.generate_if_missing.samples_per_scene}_${.image_size.0}x${.image_size.1}_seed${.generate_if_missing.seed}}
  generate_if_missing:
    paint: true
    # more of the look-alike pair than nuScenes' shares, so that detector and captioner can disagree on them
    class_frequencies: {car: 0.31, pedestrian: 0.15, barrier: 0.10, traffic_cone: 0.07, truck: 0.12,
                        construction_vehicle: 0.12, trailer: 0.025, bus: 0.02, motorcycle: 0.02, bicycle: 0.02,
                        ignored: 0.045}
stages:
  caption_lm: {enabled: false}   # no stage-0 LM: the frozen pretrained LM cannot say the colour (the oracle)
model:
  stack:
    llm_trainable: auto          # the in-code LM's embeddings and lm_head train (the demo's LM)
    # the object token adds the lift at the box centre and the image features at its projection
    object_token: box+lift+image
    visual_injection: prefix
  metrics:
    colour: true
    probe_layer: ${mta.bla.layer}
    matched_captions: true
    agreement_classes: [truck, construction_vehicle]
