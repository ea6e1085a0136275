# @package _global_
# Negative control: BLA on the captions with the colour word removed (the fact taken out of the target).
defaults:
  - override /mta: bla_only
model:
  bla_targets: without_colour
