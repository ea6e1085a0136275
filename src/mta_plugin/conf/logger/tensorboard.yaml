_target_: lightning.pytorch.loggers.TensorBoardLogger
save_dir: ${paths.output_dir}
name: tensorboard
# no placeholder `hp_metric`: mta-train writes the final evaluation (val/mAP, val/NDS, ...) as the hparams metrics
default_hp_metric: false
