# mta-train: train a BEV detection + captioning stack with MTA, then evaluate and export it.
#   mta-train                                  # the demo (= experiment=demo): synthetic data, MTA on (BLA + DCA)
#   mta-train experiment=baseline              # the same run without MTA
#   mta-train mta.bla.layer=1 mta.dca.weight=0.05 trainer.max_epochs=2
#   mta-train ckpt_path=outputs/demo/<run>/checkpoints/last.ckpt    # resume a run (a new run folder)
#   mta-train -m experiment=ablation_layer     # ℓ ∈ {1, 4, 8}, one results.json per run
# Every key below the defaults list, its default and meaning: mta_plugin.conf.schema.TrainCommand (`train_schema`).
defaults:
  - train_schema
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

mta:
  seed: ${seed}   # the heads' own stream follows the run's seed (it never draws from the global one)
