# MTA recipe for a BEVFormer detector (mmdet3d) with a captioning branch of your own.
# BEVFormerHead.forward returns {'bev_embed', 'all_cls_scores', 'all_bbox_preds', 'enc_cls_scores',
# 'enc_bbox_preds'}; `all_*` are (num_dec_layers, B, num_query, C). DCA reads the last decoder layer.
# `caption_head` and its block list / LM names are yours: set them to your module paths.
enabled: true
bla:
  layer: 4
  tap: {module: "caption_head.qformer.layers.{layer_index}", select: "[:, 0]"}
dca:
  # double quotes inside the select: mmcv 1.x's Config.pretty_text cannot print a string holding a single quote
  cls_tap: {module: pts_bbox_head, select: '["all_cls_scores"][-1]'}
  box_tap: {module: pts_bbox_head, select: '["all_bbox_preds"][-1]'}
  caption_tap: {module: caption_head.lm, select: ".logits"}
  num_classes: 10
  box_dim: 10
