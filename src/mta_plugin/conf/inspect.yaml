# mta-inspect: one training forward of the configured model; prints every module path with its output,
# so you can choose tap paths and selectors for conf/mta/<yours>.yaml.
#   mta-inspect            mta-inspect depth=3            mta-inspect model=reference_paper
defaults:
  - model: reference_demo
  - data: synthetic
  - paths: default
  - hydra: default
  - _self_
task_name: inspect
depth: null
filter: null            # only paths containing this string
loss_weights: {det: 10.0, lm: 1.0}
optimizer: {lr: 2.0e-4, weight_decay: 0.01, scheduler: cosine, warmup_steps: 0}
