# @package _global_
# Oracle: no MTA; the caption head is handed each object's colour (a learned embedding added to its object token):
# shows that the frozen LM behind LLaMA-Adapter can say the colour when the visual side carries it.
defaults:
  - override /mta: disabled
model:
  stack:
    oracle_colour: true
