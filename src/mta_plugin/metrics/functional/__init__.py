"""Functional twins of the metrics: caption scorers, 3D IoU, nuScenes detection, dense captioning, coherence."""

from mta_plugin.metrics.functional.bleu import bleu_score, sentence_bleu_scores
from mta_plugin.metrics.functional.captions import caption_scores
from mta_plugin.metrics.functional.cider import cider_d, sentence_cider_d
from mta_plugin.metrics.functional.coherence import caption_coherence, parse_caption
from mta_plugin.metrics.functional.dense_captioning import dense_captioning
from mta_plugin.metrics.functional.iou3d import box_iou_3d, box_iou_3d_pairwise, scale_iou
from mta_plugin.metrics.functional.meteor import MeteorScorer, meteor_score, sentence_meteor
from mta_plugin.metrics.functional.nuscenes_detection import (
    DetectionConfig,
    class_groups,
    nuscenes_detection,
    scene_conditions,
)
from mta_plugin.metrics.functional.rouge import rouge_l, sentence_rouge_l
from mta_plugin.metrics.functional.tokenize import ptb_tokenize, tod3cap_tokenize

__all__ = [
    "DetectionConfig",
    "MeteorScorer",
    "bleu_score",
    "box_iou_3d",
    "box_iou_3d_pairwise",
    "caption_coherence",
    "caption_scores",
    "cider_d",
    "class_groups",
    "dense_captioning",
    "meteor_score",
    "nuscenes_detection",
    "parse_caption",
    "ptb_tokenize",
    "rouge_l",
    "scale_iou",
    "scene_conditions",
    "sentence_bleu_scores",
    "sentence_cider_d",
    "sentence_meteor",
    "sentence_rouge_l",
    "tod3cap_tokenize",
]
