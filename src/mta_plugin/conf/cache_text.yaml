# mta-cache-text: encode every caption of a dataset once into the on-disk caption-embedding cache.
#   mta-cache-text                  mta-cache-text data=tod3cap mta.text_cache_dir=/data/cache
# Every key, its default and meaning: mta_plugin.conf.schema.CacheTextCommand (`cache_text_schema`).
defaults:
  - cache_text_schema
  - mta: default
  - data: synthetic
  - paths: default
  - hydra: default
  - _self_
