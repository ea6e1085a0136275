# The exact baseline: no hooks, no heads, the same loss to the last bit.
defaults:
  - default
  - _self_
enabled: false
