# Ablation: DCA alone (paper: C@0.5 113.6 / NDS 38.7).
defaults:
  - default
  - _self_
bla:
  enabled: false
