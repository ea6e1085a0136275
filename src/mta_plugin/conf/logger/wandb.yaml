# Weights & Biases, offline: the run is written to ${paths.output_dir}/wandb/offline-run-*/ and nothing goes over
# the network. Upload it later with `wandb sync <run folder>/wandb/offline-run-*`; for a live run set
# `logger.offline=false` (after `wandb login`). Needs `pip install "mta-plugin[loggers]"` (or `wandb`).
#   mta-train logger=wandb                 mta-train logger=wandb logger.project=my_project
# mta-train finishes the run at its end, so the next job of a multirun (-m) starts its own.
_target_: lightning.pytorch.loggers.WandbLogger
save_dir: ${paths.output_dir}
project: mta_plugin
name: ${task_name}
offline: true
log_model: false          # checkpoints stay in ${paths.output_dir}/checkpoints, not uploaded as artifacts
