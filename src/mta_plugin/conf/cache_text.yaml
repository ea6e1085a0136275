# mta-cache-text: encode every caption of a dataset once into the on-disk caption-embedding cache.
#   mta-cache-text                  mta-cache-text data=tod3cap mta.text_cache_dir=/data/cache
defaults:
  - mta: default
  - data: synthetic
  - paths: default
  - hydra: default
  - _self_
task_name: cache_text
splits: [train, val]
batch_size: 256
