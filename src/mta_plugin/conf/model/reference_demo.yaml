# The TOD3Cap-shaped reference stack at demo size (trains on 2 CPU cores).
_target_: mta_plugin.reference.lit.ReferenceLitModule
stack:
  preset: demo
  llm_path: null          # a local Llama 3.x checkpoint folder to caption with a real LLM
tokenizer: null           # null: mta-train builds a word-level tokenizer from the training captions
loss_weights: ${loss_weights}
optimizer: ${optimizer}
generation: {max_new_tokens: 32, top_p: null, temperature: 1.0}
# Start from another run's weights (TOD3Cap stage 2 from stage 1): a Lightning or inference checkpoint;
# only the keys under init_from_modules (null: all) are loaded, missing / unexpected keys go to the log
# and results.json, shape mismatches are refused.
init_from: null
init_from_modules: null
metrics: {iou_thresholds: [0.25, 0.5], meteor: false, mode: paper, detection: true, coherence: true}
