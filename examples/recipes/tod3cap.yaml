# MTA recipe for the real TOD3Cap code base (jxbbb/TOD3Cap, tod3cap_camera/: mmdet3d 0.17 BEVFormer +
# LLaMA_adapter captioner). How to wire it into the detector: docs/recipes/tod3cap_mmcv.md.
# In an mmcv config, pass this mapping as `mta=dict(...)` of the `model` dict (stage 3 only).
#
# Module paths, read from TOD3Cap's code (relative to the `BEVFormer` detector):
#   pts_bbox_head                       BEVFormerHead; forward returns a dict with `all_cls_scores` and
#                                       `all_bbox_preds` (6, B, 900, 10). Also called under torch.no_grad() by
#                                       `obtain_history_bev` (only_bev=True): MTA ignores calls without grad.
#   llama_adapter.visual_blocks.<i>     8 timm Blocks (768-d) over [box token; 100 BEV tokens]; token 0 = the box.
#   llama_adapter.llama.output          LLaMA's final Linear: logits [8, 512, 32000] of one sample's 8 captions.
# `BEVFormer.caption_head` calls `llama_adapter` once per sample (8 rows each), so both adapter taps use
# `call: all`: the step's rows are sample 0's 8, then sample 1's, ... (the order `query_index` must follow).
enabled: true
text_encoder: {kind: hf_clip, name_or_path: /models/clip-vit-base-patch32}  # the paper's CLIP text tower
text_cache_dir: /data/mta_text_cache
# exclude_captions defaults to TOD3Cap's fallback "The object is ignored" (objects without a caption)
bla:
  weight: 1.0
  layer: 4
  objective: mse
  tap: {module: "llama_adapter.visual_blocks.{layer_index}", select: "[:, 0]", call: all}
  in_dim: 768
dca:
  weight: 0.01
  objective: clip
  num_prompts: 16
  dim: 256
  # double quotes inside the select: mmcv 1.x's Config.pretty_text cannot print a string holding a single quote
  cls_tap: {module: pts_bbox_head, select: '["all_cls_scores"][-1]'}
  box_tap: {module: pts_bbox_head, select: '["all_bbox_preds"][-1]'}
  caption_tap: {module: llama_adapter.llama.output, select: "", call: all}
  num_classes: 10
  box_dim: 10
  caption_dim: 32000          # TOD3Cap's LLaMA-7B tokenizer (its adapter asserts vocab_size == 32000)
  # Φ^cap projects the caption logits through the LM's frozen output embedding; TOD3Cap's LLaMA is not a Hugging
  # Face model (no get_output_embeddings()), so name the weight: the Linear that makes the logits
  output_embedding: llama_adapter.llama.output.weight
