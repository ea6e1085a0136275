# mta-eval: evaluate a checkpoint (full or inference) on a split, with the data settings it was trained with.
#   mta-eval checkpoint=outputs/demo/<run>/checkpoints/last.ckpt
#   mta-eval checkpoint=... split=val meteor=true
# `data` comes from the checkpoint's run (its stored config); a `data.*` override that differs from it warns.
defaults:
  - data: synthetic
  - paths: default
  - hydra: default
  - _self_
task_name: eval
checkpoint: ???
split: val
meteor: false
mode: null              # paper | tod3cap_compat (null: as trained)
bev_samples: 4
allow_pickle: false     # Lightning checkpoints hold only plain data; set true only for files you trust
