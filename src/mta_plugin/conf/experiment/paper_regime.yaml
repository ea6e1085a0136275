# @package _global_
# The paper's regime on the synthetic data: a pretrained, frozen LLM captioning through LLaMA-Adapter, a detector
# that starts from its own stage-1 run (TOD3Cap's recipe), BLA targets from the pretrained MiniLM.
#   mta-train experiment=paper_regime                 # MTA (BLA + DCA)
#   mta-train experiment=paper_regime mta=disabled    # the same run without MTA
# Stage 0 trains the in-code Llama as a language model on the training captions alone (no scene); the run loads
# it through model.stack.llm_path, so the LLM is frozen and only LLaMA-Adapter's prompts and gates (with the
# Q-Former and the visual side) train. Stage 1 trains the detector alone (MTA off, LM loss weight 0); the run
# loads its img_backbone and pts_bbox_head through model.init_from. Both stages are built once into
# stages.cache_dir (keyed by a hash of what determines them, under a file lock) and reused by every arm and
# seed: the arms differ only in the MTA loss. The arm's `seed` never enters a stage.
defaults:
  - demo
task_name: paper_regime
stages:
  cache_dir: ${oc.env:MTA_STAGE_CACHE,.cache/mta_stages}
  caption_lm: {enabled: true, steps: 1500, batch_size: 64, lr: 3.0e-3, weight_decay: 0.01, warmup_steps: 50, seed: 0}
  detector: {enabled: true, epochs: 5, seed: 0, modules: [stack.img_backbone, stack.pts_bbox_head]}
model:
  stack:
    llm_trainable: adapter   # LLaMA-Adapter proper: the pretrained LLM, its embeddings and lm_head stay frozen
trainer:
  max_epochs: 3
