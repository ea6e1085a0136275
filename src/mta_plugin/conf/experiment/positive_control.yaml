# @package _global_
# The positive control of MTA (docs/evaluating_mta.md, "The positive control"): painted synthetic data, where each
# object's paint colour (4 colours, drawn independently of class, place and motion) shows in the cameras and is
# named in its caption, but is in no box code; truck and construction vehicle share one size and motion and differ
# only by the trim along their sides. The regime is the paper's (experiment=paper_regime): a caption-pretrained LM
# frozen behind LLaMA-Adapter, a detector from its own stage-1 run, BLA targets from MiniLM.
#   mta-train experiment=positive_control                        # MTA (BLA + DCA), one arm
#   mta-train experiment=positive_control arm=baseline           # the same run without MTA (arms: conf/arm/)
# Readouts in results.json: colour/* (colour named in the GT-box captions, teacher-forced at the colour word, linear
# probe on BLA's q_ℓ) and agreement/* (does a matched detection's caption name the detection's class).
# The object token adds the BEV feature at the box centre (model.stack.object_token=box+bev, not in TOD3Cap): with
# TOD3Cap's token alone the strided BEV tokens keep one BEV cell in 64 and the captioner cannot see an object's
# paint at all (docs/evaluating_mta.md says what this rules in and out).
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
model:
  stack:
    object_token: box+bev
    # TOD3Cap's injection: zero-init gated attention in the LLM's last layers (a frozen LM ignores a prefix)
    visual_injection: adapter
  metrics:
    colour: true
    probe_layer: ${mta.bla.layer}
    matched_captions: true
    agreement_classes: [truck, construction_vehicle]
