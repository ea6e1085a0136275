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
batch_size: 256      # captions per encoder call, for batch-invariant encoders (or exact=false)
chunk_size: 256      # captions between two flushes to disk: a killed run loses at most this many
exact: true          # encode each caption alone: embeddings equal whichever way the cache is filled
progress: true       # tqdm progress bar on stderr
