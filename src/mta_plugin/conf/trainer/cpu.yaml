_target_: lightning.pytorch.Trainer
accelerator: cpu
devices: 1
max_epochs: 10
max_steps: -1              # -1: no step limit (set to stop after this many optimizer steps)
limit_train_batches: null  # null: every batch; an int (batches) or a float (fraction) per epoch
limit_val_batches: null
precision: 32-true
gradient_clip_val: 35.0
log_every_n_steps: 5
num_sanity_val_steps: 0
check_val_every_n_epoch: 1
deterministic: false
enable_progress_bar: true
default_root_dir: ${paths.output_dir}
