# Ablation: BLA objective = cosine (DCA unchanged).
defaults:
  - default
  - _self_
bla:
  objective: cosine
