# mta-export: export the bare inference graph (ONNX and torch.export) with a parity check.
#   mta-export checkpoint=outputs/demo/<run>/checkpoints/last.ckpt
defaults:
  - data: synthetic
  - _self_
task_name: export
checkpoint: ???
onnx: true
torch_export: true
allow_pickle: false
paths:
  output_dir: ${hydra:runtime.output_dir}
hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
