# @package _global_
# Plumbing check: BLA with an ideal target, the text encoder's embedding of the colour word alone.
defaults:
  - override /mta: bla_only
model:
  bla_targets: colour
