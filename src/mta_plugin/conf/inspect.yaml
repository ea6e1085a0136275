# mta-inspect: one training forward of the configured model; prints every module path with its output,
# so you can choose tap paths and selectors for conf/mta/<yours>.yaml.
#   mta-inspect            mta-inspect depth=3            mta-inspect model=reference_paper
# Every key, its default and meaning: mta_plugin.conf.schema.InspectCommand (`inspect_schema`).
defaults:
  - inspect_schema
  - model: reference_demo
  - data: synthetic
  - paths: default
  - hydra: default
  - _self_
