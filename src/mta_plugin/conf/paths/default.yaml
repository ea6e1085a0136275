# Where a run writes. Every top-level config takes this group, so one override moves every run:
#   mta-train paths.log_dir=/scratch/runs
# log_dir: the root of all run folders (relative: to the current directory).
log_dir: outputs
# sweep_dir: the root of multirun (-m) folders.
sweep_dir: multirun
# output_dir: this run's folder, the one Hydra created (outputs/<task_name>/<time>, or a multirun subfolder).
output_dir: ${hydra:runtime.output_dir}
