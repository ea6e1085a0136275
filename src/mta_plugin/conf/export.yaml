# mta-export: export the bare inference graph (ONNX and torch.export) with a parity check.
#   mta-export checkpoint=outputs/demo/<run>/checkpoints/inference.ckpt
# `data` (for the example input) comes from the checkpoint's run; a `data.*` override that differs warns.
# Every key, its default and meaning: mta_plugin.conf.schema.ExportCommand (`export_schema`).
defaults:
  - export_schema
  - data: synthetic
  - paths: default
  - hydra: default
  - _self_
