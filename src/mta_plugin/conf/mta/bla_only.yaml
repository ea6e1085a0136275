# Ablation: BLA alone (paper: C@0.5 111.9 / NDS 38.9).
defaults:
  - default
  - _self_
dca:
  enabled: false
