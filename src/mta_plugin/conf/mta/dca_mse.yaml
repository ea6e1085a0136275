# Ablation: DCA objective = mse (BLA unchanged).
defaults:
  - default
  - _self_
dca:
  objective: mse
