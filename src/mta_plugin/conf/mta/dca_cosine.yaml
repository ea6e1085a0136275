# Ablation: DCA objective = cosine (BLA unchanged).
defaults:
  - default
  - _self_
dca:
  objective: cosine
