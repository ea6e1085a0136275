# MTA on the reference stack: BLA (λ1 = 1, ℓ = 4, mse) + DCA (λ2 = 1e-2, clip), the paper's settings.
# Every key and its default come from the dataclasses (`schema` below: mta_plugin.config.MTAConfig, BLAConfig,
# DCAConfig, MonitorConfig; their docstrings say what each key does; `mta-train --cfg job -p mta` prints the
# composed block). This file holds only the reference stack's tap paths and what differs from those defaults.
# Tap paths are relative to the LightningModule (`stack.` is the wrapped TOD3CapLite). For your own stack, copy
# this file to conf/mta/<yours>.yaml and change the `module` paths (run `mta-inspect` to list them).
defaults:
  - schema
  - _self_
text_cache_dir: ${oc.env:MTA_TEXT_CACHE,.cache/mta_text}
text_encoder:
  kind: minilm            # the embedded all-MiniLM-L6-v2 (offline); hf_clip | precomputed | hashing also available
bla:
  tap:
    module: stack.caption_head.visual_blocks.{layer_index}
    select: "[:, 0]"      # the object token
dca:
  cls_tap: {module: stack.pts_bbox_head, select: "['all_cls_scores'][-1]"}
  box_tap: {module: stack.pts_bbox_head, select: "['all_bbox_preds'][-1]"}
  caption_tap: {module: stack.caption_head.llm, select: ".logits"}
