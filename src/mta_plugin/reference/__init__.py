"""A compact TOD3Cap-shaped reference stack (pure PyTorch, no mmcv) for demos, tests, benchmarks.

``TOD3CapLite`` = ``img_backbone`` (small CNN) + ``pts_bbox_head`` (BEVFormer-shaped head:
geometric BEV lift, learnable BEV queries, DETR decoder with per-layer cls / reg branches,
Hungarian-matched focal + L1 losses) + ``caption_head`` (TOD3Cap's ``LLaMA_adapter`` layout:
BEV tokens + box token → 8 relation blocks → visual prefix → Llama with PEFT LLaMA-Adapter).

Tap paths (the module names MTA hooks), as in TOD3Cap:

* ``pts_bbox_head`` → dict with ``bev_embed`` (H*W, B, C), ``all_cls_scores`` and
  ``all_bbox_preds`` (L, B, Q, 10); box centres are metric (BEVFormer's convention);
* ``caption_head.visual_blocks.<i>`` (i = 0..7) → ``[B*M, 1 + n_bev, qformer_dim]``, token 0 is
  the object token (BLA at block l = i + 1);
* ``caption_head.llm`` → the LLM output, ``.logits`` ``[B*M, T, V]``; rows and positions are
  described by ``TrainOutput.caption_targets`` (``query_index``, ``caption_mask``, ``valid``).

Example:
    >>> import torch
    >>> from mta_plugin.reference import build_reference_stack
    >>> model = build_reference_stack("demo", caption_corpus=["a car is parked ."])
    >>> out = model(torch.rand(1, 6, 3, 90, 160), torch.eye(3).expand(1, 6, 3, 3),
    ...             torch.eye(4).expand(1, 6, 4, 4))
    >>> tuple(out["cls_scores"].shape), tuple(out["bbox_preds"].shape)
    ((1, 100, 10), (1, 100, 10))
"""

from mta_plugin.reference.backbone import ImageBackbone
from mta_plugin.reference.bev_encoder import LiftBEVEncoder, bev_pillar_points, project_to_cameras
from mta_plugin.reference.bev_head import BEVFormerLiteHead
from mta_plugin.reference.caption_head import LLaMAAdapterCaptioner, RelationBlock
from mta_plugin.reference.factory import (
    PRESETS,
    build_reference_stack,
    load_reference_stack,
    preset,
    save_reference_stack,
)
from mta_plugin.reference.llm import (
    LLM_TRAINABLE,
    apply_llama_adapter,
    build_small_llama,
    load_llama,
    set_llm_trainable,
)
from mta_plugin.reference.losses import sigmoid_focal_loss, weighted_l1_loss
from mta_plugin.reference.matching import Assignment, assign_queries, hungarian_match
from mta_plugin.reference.model import TOD3CapLite, TrainOutput, decode_detections
from mta_plugin.reference.nms_free_coder import BEVFORMER_POST_CENTER_RANGE, NMSFreeCoder
from mta_plugin.reference.tokenizer import build_word_tokenizer, load_tokenizer, save_tokenizer

__all__ = [
    "BEVFORMER_POST_CENTER_RANGE",
    "LLM_TRAINABLE",
    "PRESETS",
    "Assignment",
    "BEVFormerLiteHead",
    "ImageBackbone",
    "LLaMAAdapterCaptioner",
    "LiftBEVEncoder",
    "NMSFreeCoder",
    "RelationBlock",
    "TOD3CapLite",
    "TrainOutput",
    "apply_llama_adapter",
    "assign_queries",
    "bev_pillar_points",
    "build_reference_stack",
    "build_small_llama",
    "build_word_tokenizer",
    "decode_detections",
    "hungarian_match",
    "load_llama",
    "load_reference_stack",
    "load_tokenizer",
    "preset",
    "project_to_cameras",
    "save_reference_stack",
    "save_tokenizer",
    "set_llm_trainable",
    "sigmoid_focal_loss",
    "weighted_l1_loss",
]
