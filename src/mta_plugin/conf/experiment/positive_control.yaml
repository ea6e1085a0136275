# @package _global_
# The positive control of MTA (docs/evaluating_mta.md, "The positive control"): painted synthetic data, where each
# object's paint colour (4 colours, drawn independently of class, place and motion) shows in the cameras and is
# named in its caption, but is in no box code; truck and construction vehicle share one size and motion and differ
# only by the trim along their sides. A detector from its own stage-1 run (TOD3Cap's recipe), BLA targets from
# MiniLM. NOT YET CALIBRATED: in every regime tried (docs/evaluating_mta.md, "Calibration record") the baseline's
# captions name the colour at chance, so the sweep cannot show an effect yet. The LM here is the demo's (in-code
# Llama, embeddings and lm_head trained): the caption-pretrained frozen LM of paper_regime did not say the colour
# even when handed it (the oracle), whichever way the visual tokens reached it.
#   mta-train experiment=positive_control                        # MTA (BLA + DCA), one arm
#   mta-train experiment=positive_control arm=baseline           # the same run without MTA (arms: conf/arm/)
# Readouts in results.json: colour/* (colour named in the GT-box captions, teacher-forced at the colour word, linear
# probe on BLA's q_ℓ) and agreement/* (does a matched detection's caption name the detection's class).
# The object token adds the lift's features at the box centre (model.stack.object_token=box+lift, not in TOD3Cap):
# with TOD3Cap's token alone the strided BEV tokens keep one BEV cell in 64, and the BEV itself carries no colour.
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
    # the object token adds the lift at the box centre: the detector's BEV encoder leaves the colour at chance
    object_token: box+lift
    visual_injection: prefix
  metrics:
    colour: true
    probe_layer: ${mta.bla.layer}
    matched_captions: true
    agreement_classes: [truck, construction_vehicle]
