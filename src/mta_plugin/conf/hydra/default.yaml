# Hydra's own settings, shared by every mta-* command: run folders under ${paths.log_dir}/<task_name>/,
# multirun folders under ${paths.sweep_dir}/<task_name>/, and the current directory left alone.
run:
  dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${paths.sweep_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}   # each run's results.json records its overrides
job:
  chdir: false
