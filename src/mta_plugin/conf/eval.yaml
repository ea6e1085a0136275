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
gt_box_captions: true   # GT-CIDEr / GT-BLEU-4 / GT-ROUGE-L from GT boxes and GT-NLL / GT-PPL (teacher-forced)
gt_box_max_objects: null   # at most this many GT objects per sample for them; null: all with a caption
coherence: true         # coherence/class, /direction, /distance: each caption against its own box
allow_pickle: false     # Lightning checkpoints hold only plain data; set true only for files you trust
