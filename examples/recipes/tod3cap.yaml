# MTA recipe for the real TOD3Cap code base (mmdet3d BEVFormer + LLaMA_adapter captioner).
# Copy to conf/mta/tod3cap_real.yaml of your project (or pass as `mta:` to MTACallback).
#
# Module names come from TOD3Cap's code (DESIGN.md section 3):
#   detector  BEVFormer(MVXTwoStageDetector) -> `pts_bbox_head` returns a dict with
#             `all_cls_scores` (6, B, 900, 10) and `all_bbox_preds` (6, B, 900, 10)
#   captioner LLaMA_adapter -> `visual_blocks` (8 blocks, 768-d) over [box token; 100 BEV tokens],
#             LLaMA `llama`, whose final projection `llama.output` returns the logits [R, T, V]
# CAPTIONER below is the attribute path under which your build holds the LLaMA_adapter
# (print(model) or `mta-inspect` tells; replace it before use).
# Targets to pass to `mta_loss` / `MTA.compute` each step:
#   captions      the `final_caption` of the 8 matched positives per sample (TOD3Cap repeats when fewer:
#                 pass valid=False for the repeats so they are not negatives of themselves)
#   query_index   [R, 2] (sample, query) from the head's Hungarian assignment (`pos_inds`)
#   caption_mask  [R, T] True at the logits positions that predict caption tokens (labels != 0)
enabled: true
text_encoder: {kind: hf_clip, name_or_path: /models/clip-vit-base-patch32}  # the paper's CLIP text tower
text_cache_dir: /data/mta_text_cache
bla:
  weight: 1.0
  layer: 4
  objective: mse
  tap: {module: "CAPTIONER.visual_blocks.{layer_index}", select: "[:, 0]"}
  in_dim: 768
dca:
  weight: 0.01
  objective: clip
  num_prompts: 16
  dim: 256
  cls_tap: {module: pts_bbox_head, select: "['all_cls_scores'][-1]"}
  box_tap: {module: pts_bbox_head, select: "['all_bbox_preds'][-1]"}
  caption_tap: {module: CAPTIONER.llama.output, select: ""}
  num_classes: 10
  box_dim: 10
  caption_dim: 32000          # LLaMA-2 vocabulary; 128256 for Llama 3.x
