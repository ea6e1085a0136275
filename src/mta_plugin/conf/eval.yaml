# mta-eval: evaluate a checkpoint (full or inference) on a split.
#   mta-eval checkpoint=outputs/demo/<run>/checkpoints/last.ckpt
#   mta-eval checkpoint=... split=val meteor=true data=tod3cap
defaults:
  - data: synthetic
  - _self_
task_name: eval
checkpoint: ???
split: val
meteor: false
mode: null              # paper | tod3cap_compat (null: as trained)
bev_samples: 4
allow_pickle: false     # Lightning checkpoints hold only plain data; set true only for files you trust
paths:
  output_dir: ${hydra:runtime.output_dir}
hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
