# Ablation: BLA objective = clip (DCA unchanged).
defaults:
  - default
  - _self_
bla:
  objective: clip
