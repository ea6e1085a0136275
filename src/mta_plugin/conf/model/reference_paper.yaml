# The reference stack at TOD3Cap's sizes: 900 queries, 6 decoder layers, 256-d, 50x50 BEV,
# 8 relation Q-Former blocks of 768 / 16 heads. Give `stack.llm_path` for a real Llama 3.x.
defaults:
  - reference_demo
  - _self_
stack:
  preset: paper
