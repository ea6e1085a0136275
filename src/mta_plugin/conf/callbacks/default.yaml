# The callbacks of mta-train, one `_target_` node each (instantiated in key order). Add your own by override:
#   mta-train +callbacks.lr_monitor._target_=lightning.pytorch.callbacks.LearningRateMonitor
# remove one with `~callbacks.model_checkpoint`, or change one: callbacks.model_checkpoint.every_n_epochs=2.
mta:
  _target_: mta_plugin.lightning.MTACallback
  config: ${mta}
  # written at the end of fit without any MTA key; loads strict into the model built without MTA
  inference_checkpoint: ${paths.output_dir}/checkpoints/inference.ckpt
  # encode the datamodule's training captions into mta.text_cache_dir before fit (see warm_text_cache in train.yaml)
  warm_captions_from_datamodule: ${warm_text_cache}
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  save_last: true           # last.ckpt: resume with `mta-train ckpt_path=.../last.ckpt`
  every_n_epochs: 1
  save_top_k: -1
