# mta-export: export the bare inference graph (ONNX and torch.export) with a parity check.
#   mta-export checkpoint=outputs/demo/<run>/checkpoints/inference.ckpt
# `data` (for the example input) comes from the checkpoint's run; a `data.*` override that differs warns.
defaults:
  - data: synthetic
  - paths: default
  - hydra: default
  - _self_
task_name: export
checkpoint: ???
onnx: true
torch_export: true
allow_pickle: false
