# mta-eval: evaluate a checkpoint (full or inference) on a split, with the data settings it was trained with.
#   mta-eval checkpoint=outputs/demo/<run>/checkpoints/last.ckpt
#   mta-eval checkpoint=... split=val meteor=true
# `data` comes from the checkpoint's run (its stored config); a `data.*` override that differs from it warns.
# Every key, its default and meaning: mta_plugin.conf.schema.EvalCommand (`eval_schema`).
defaults:
  - eval_schema
  - data: synthetic
  - paths: default
  - hydra: default
  - _self_
