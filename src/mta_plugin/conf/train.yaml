# mta-train: train a BEV detection + captioning stack with MTA, then evaluate and export it.
#   mta-train                                  # the demo (= experiment=demo): synthetic data, MTA on (BLA + DCA)
#   mta-train experiment=baseline              # the same run without MTA
#   mta-train mta.bla.layer=1 mta.dca.weight=0.05 trainer.max_epochs=2
#   mta-train ckpt_path=outputs/demo/<run>/checkpoints/last.ckpt    # resume a run (a new run folder)
#   mta-train -m experiment=ablation_layer     # ℓ ∈ {1, 4, 8}, one results.json per run
defaults:
  - mta: default
  - model: reference_demo
  - data: synthetic
  - trainer: cpu
  - logger: csv
  - callbacks: default
  - paths: default
  - hydra: default
  - _self_
  - scale: demo        # demo | paper: model, data, trainer and optimizer sizes (conf/scale/)
  - experiment: demo

task_name: train
seed: 0
# torch's intra-op threads for this run (null: torch's default, the core count). The thread count changes how
# reductions round, and 800 steps amplify that: compare runs only at one thread count (experiment=compare fixes
# it; results.json records it and mta-compare checks it)
torch_threads: null
mta:
  seed: ${seed}   # the heads' own stream follows the run's seed (it never draws from the global one)
# cached preparation stages shared by every arm (experiment=paper_regime): stage 0 pretrains the LM on the
# captions, stage 1 the detector; null: none (see mta_plugin.reference.stages)
stages: null
# a multirun (-m) re-run into the same hydra.sweep.dir skips the runs that completed with the same config and redoes
# the unfinished ones (their folders moved aside to <run>.interrupted-<time>); false: redo every run (a completed
# one moved aside to <run>.replaced-<time>). Single runs (no -m) always write a new folder (mta_plugin.cli._resume)
skip_completed: true
# a Lightning checkpoint (last.ckpt) to resume from: global step, optimizer, schedulers, MTA heads and counters
ckpt_path: null
loss_weights: {det: 10.0, lm: 1.0}   # (α, β)
optimizer: {lr: 2.0e-4, weight_decay: 0.01, scheduler: cosine, warmup_steps: 0}
# encode the training captions into mta.text_cache_dir before fit, so no training step encodes; the cache's
# one fill rule (sorted, each caption alone) gives the same BLA targets whether it was cold, warm or skipped.
# Read by callbacks.mta.warm_captions_from_datamodule (conf/callbacks/default.yaml)
warm_text_cache: true
evaluate:
  after_fit: true
  split: val
  bev_samples: 4        # BEV pictures written (and logged) after the run
  # also caption every GT object with a caption from its GT box (GT-CIDEr, GT-BLEU-4, GT-ROUGE-L) and score
  # the GT captions teacher-forced (GT-NLL, nats per caption token; GT-PPL): the captioner's own quality,
  # which m@IoU (≈ recall@k × caption quality) cannot show at a low mAP; applies to validation during fit too
  gt_box_captions: true
  # at most this many GT objects per sample (lowest GT index first); null: all (demo: +46 % evaluation CPU time)
  gt_box_max_objects: null
export:
  enabled: true
  onnx: true
  torch_export: true
