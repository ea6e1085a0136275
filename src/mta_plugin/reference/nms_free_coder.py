"""BEVFormer's NMS-free box decoding: the top ``max_num`` of all query × class scores.

The rules of ``NMSFreeCoder.decode_single`` in BEVFormer
(``projects/mmdet3d_plugin/core/bbox/coders/nms_free_coder.py``; ``max_num=300`` and
``post_center_range=[-61.2, -61.2, -10.0, 61.2, 61.2, 10.0]`` in its nuScenes configs):

1. the sigmoid of the last decoder layer's ``[Q, C]`` class logits, flattened, top ``max_num``;
2. ``label = index % C`` and ``query = index // C``, so one query may give boxes of several
   classes (DETR-style heads have no background class and no NMS);
3. each pair's box is the query's decoded box code;
4. optional score threshold: keep ``score > t``; when nothing passes, ``t`` is lowered by a
   factor 0.9 (keeping ``score >= t``) until something passes, or, below 0.01, everything is kept;
5. boxes whose centre ``(x, y, z)`` lies outside the post-center range (bounds inclusive) are
   dropped.

Two deliberate differences: ``max_num`` is clipped to ``Q * C`` (BEVFormer's ``topk`` raises
when there are fewer pairs, as in small test stacks), and ``post_center_range=None`` keeps every
centre (BEVFormer raises ``NotImplementedError``). A threshold of ``0.0`` is applied as given
(BEVFormer's ``if self.score_threshold:`` skips it; every sigmoid score is > 0 either way).

TOD3Cap captions a different set: the top 64 (query, class) pairs of the same flattened ranking,
with no threshold and no range filter (``bevformer.py``, ``num_bboxes = 64``); that is
``NMSFreeCoder(max_num=64, post_center_range=None)``, see
:func:`mta_plugin.reference.model.decode_detections`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mta_plugin.boxes import BOX_CODE_SIZE, decode_boxes
from mta_plugin.errors import MTAConfigError, ShapeError

BEVFORMER_POST_CENTER_RANGE = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
"""BEVFormer's nuScenes post-center range: the point-cloud range grown by 10 m (x, y) / to ±10 m (z)."""

_THRESHOLD_DECAY = 0.9
_THRESHOLD_FLOOR = 0.01


@dataclass(frozen=True)
class NMSFreeCoder:
    """Decode ``[B, Q, C]`` class logits and ``[B, Q, 10]`` box codes into boxes (module docstring).

    Args:
        max_num: pairs kept per sample before the filters (BEVFormer: 300).
        score_threshold: ``None`` (off, BEVFormer's nuScenes setting) or a value in [0, 1].
        post_center_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in metres, or ``None``.

    Raises:
        MTAConfigError: for a non-positive ``max_num``, a threshold outside [0, 1] or a range
            that is not six increasing bounds.

    Example:
        >>> cls = torch.full((1, 2, 3), -9.0)
        >>> cls[0, 1, 0], cls[0, 1, 2] = 2.0, 1.0  # one query, two classes
        >>> out = NMSFreeCoder(max_num=2).decode(cls, torch.zeros(1, 2, 10))[0]
        >>> out["query_index"].tolist(), out["labels"].tolist()
        ([1, 1], [0, 2])
    """

    max_num: int = 300
    score_threshold: float | None = None
    post_center_range: tuple[float, ...] | None = BEVFORMER_POST_CENTER_RANGE

    def __post_init__(self) -> None:
        if isinstance(self.max_num, bool) or int(self.max_num) != self.max_num or self.max_num < 1:
            raise MTAConfigError(
                f"Expected `max_num` (build config `det_max_num`) to be a positive int, got {self.max_num!r}"
            )
        object.__setattr__(self, "max_num", int(self.max_num))
        if self.score_threshold is not None:
            t = float(self.score_threshold)
            if not 0.0 <= t <= 1.0:
                raise MTAConfigError(
                    "Expected `score_threshold` (build config `det_score_threshold`) to be None or in "
                    f"[0, 1], got {self.score_threshold!r}"
                )
            object.__setattr__(self, "score_threshold", t)
        if self.post_center_range is not None:
            object.__setattr__(self, "post_center_range", _check_range(self.post_center_range))

    def decode(self, cls_scores: torch.Tensor, bbox_preds: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        """Per sample ``{"boxes" [K, 9], "scores" [K], "labels" [K], "query_index" [K], "box_codes" [K, 10]}``.

        Args:
            cls_scores: ``[B, Q, C]`` logits of the last decoder layer.
            bbox_preds: ``[B, Q, 10]`` box codes of the last decoder layer.

        Returns:
            One dict per sample, sorted by descending score; ``K <= min(max_num, Q * C)``.

        Raises:
            ShapeError: if the shapes do not fit together.
        """
        _check_inputs(cls_scores, bbox_preds)
        return [self.decode_single(c, b) for c, b in zip(cls_scores, bbox_preds)]

    def decode_single(self, cls_scores: torch.Tensor, bbox_preds: torch.Tensor) -> dict[str, torch.Tensor]:
        """One sample: ``[Q, C]`` logits and ``[Q, 10]`` codes (see :meth:`decode`)."""
        num_classes = cls_scores.shape[-1]
        k = min(self.max_num, cls_scores.numel())
        scores, index = cls_scores.sigmoid().flatten().topk(k)
        labels = index % num_classes
        query_index = index // num_classes
        codes = bbox_preds[query_index]
        boxes = decode_boxes(codes)
        keep = torch.ones_like(scores, dtype=torch.bool)
        if self.score_threshold is not None:
            keep &= _threshold_mask(scores, self.score_threshold)
        if self.post_center_range is not None:
            bounds = torch.tensor(self.post_center_range, dtype=boxes.dtype, device=boxes.device)
            centre = boxes[:, :3]
            keep &= ((centre >= bounds[:3]) & (centre <= bounds[3:])).all(dim=1)
        return {
            "boxes": boxes[keep],
            "scores": scores[keep],
            "labels": labels[keep],
            "query_index": query_index[keep],
            "box_codes": codes[keep],
        }


def _threshold_mask(scores: torch.Tensor, threshold: float) -> torch.Tensor:
    """BEVFormer's threshold with its fallback: lower it until some box passes (module docstring)."""
    mask = scores > threshold
    current = threshold
    while not bool(mask.any()):
        current *= _THRESHOLD_DECAY
        if current < _THRESHOLD_FLOOR:
            return torch.ones_like(mask)
        mask = scores >= current
    return mask


def _check_range(bounds: Sequence[float]) -> tuple[float, ...]:
    values = tuple(float(v) for v in bounds)
    if len(values) != 6 or not all(math.isfinite(v) for v in values) or any(
        values[i] >= values[i + 3] for i in range(3)
    ):
        raise MTAConfigError(
            "Expected `post_center_range` (build config `det_post_center_range`) to be None or "
            f"[x_min, y_min, z_min, x_max, y_max, z_max] with min < max, got {list(bounds)}"
        )
    return values


def _check_inputs(cls_scores: torch.Tensor, bbox_preds: torch.Tensor) -> None:
    if cls_scores.dim() != 3:
        raise ShapeError(f"Expected `cls_scores` to be [B, Q, C], got {tuple(cls_scores.shape)}")
    batch, queries = cls_scores.shape[:2]
    if tuple(bbox_preds.shape) != (batch, queries, BOX_CODE_SIZE):
        raise ShapeError(
            f"Expected `bbox_preds` to be [{batch}, {queries}, {BOX_CODE_SIZE}] (as `cls_scores`), got "
            f"{tuple(bbox_preds.shape)}"
        )
