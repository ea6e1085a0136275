"""Hungarian assignment of object queries to ground truth, as BEVFormer's ``HungarianAssigner3D``.

Cost per (query, GT) pair = ``cls_weight * focal_cost + reg_weight * L1 cost`` with BEVFormer's
defaults (``FocalLossCost(weight=2.0)``, ``BBox3DL1Cost(weight=0.25)`` on the first 8 values of
the box code, i.e. without velocity). The optimal one-to-one assignment is found with
``scipy.optimize.linear_sum_assignment``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from mta_plugin.errors import ShapeError


class Assignment(NamedTuple):
    """One sample's matching: ``query_index[k]`` is matched to ``gt_index[k]``.

    Both are int64 of equal length (``min(Q, G)``), sorted by ``gt_index``.
    """

    query_index: torch.Tensor
    gt_index: torch.Tensor


def hungarian_match(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum-cost one-to-one matching of the rows and columns of ``cost``.

    Args:
        cost: ``[R, C]`` finite cost matrix (rectangular allowed).

    Returns:
        ``(rows, cols)`` int64 tensors of length ``min(R, C)`` on ``cost``'s device, sorted by
        ``rows``; ``cost[rows, cols].sum()`` is minimal.

    Example:
        >>> hungarian_match(torch.tensor([[4.0, 1.0], [2.0, 0.0], [3.0, 2.0]]))
        (tensor([0, 1]), tensor([1, 0]))
    """
    from scipy.optimize import linear_sum_assignment

    if cost.dim() != 2:
        raise ShapeError(f"Expected `cost` to be a 2-D matrix, got {tuple(cost.shape)}")
    if cost.numel() == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=cost.device)
        return empty, empty.clone()
    if not torch.isfinite(cost).all():
        raise ShapeError("Expected `cost` to hold only finite values, got NaN or inf")
    rows, cols = linear_sum_assignment(cost.detach().to(torch.float64).cpu().numpy())
    as_tensor = lambda a: torch.as_tensor(a, dtype=torch.int64, device=cost.device)  # noqa: E731
    return as_tensor(rows), as_tensor(cols)


def focal_cost(
    cls_logits: torch.Tensor,
    gt_labels: torch.Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
    eps: float = 1e-12,
) -> torch.Tensor:
    """Focal classification cost ``[Q, G]`` (mmdet's ``FocalLossCost``).

    ``cost[q, g] = pos(p) - neg(p)`` at ``p = sigmoid(cls_logits[q, gt_labels[g]])`` with
    ``pos(p) = -alpha (1 - p)^gamma log(p)`` and ``neg(p) = -(1 - alpha) p^gamma log(1 - p)``.
    """
    prob = cls_logits.sigmoid()
    neg = -(1 - prob + eps).log() * (1 - alpha) * prob.pow(gamma)
    pos = -(prob + eps).log() * alpha * (1 - prob).pow(gamma)
    return pos[:, gt_labels] - neg[:, gt_labels]


def box_l1_cost(bbox_preds: torch.Tensor, gt_codes: torch.Tensor, dims: int = 8) -> torch.Tensor:
    """L1 distance ``[Q, G]`` between the first ``dims`` values of predicted and GT box codes."""
    return torch.cdist(bbox_preds[:, :dims], gt_codes[:, :dims], p=1)


@torch.no_grad()
def assign_queries(
    cls_logits: torch.Tensor,
    bbox_preds: torch.Tensor,
    gt_codes: torch.Tensor,
    gt_labels: torch.Tensor,
    cls_weight: float = 2.0,
    reg_weight: float = 0.25,
) -> Assignment:
    """Match one sample's queries to its ground truth.

    Args:
        cls_logits: ``[Q, num_classes]`` classification logits.
        bbox_preds: ``[Q, 10]`` predicted box codes (metric centres).
        gt_codes: ``[G, 10]`` GT box codes (``mta_plugin.boxes.encode_boxes``).
        gt_labels: ``[G]`` int64 class indices.
        cls_weight: weight of the focal cost.
        reg_weight: weight of the L1 cost.

    Returns:
        The :class:`Assignment`, sorted by GT index. The cost is computed in fp32 whatever the inputs' dtype.
    """
    if gt_codes.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=cls_logits.device)
        return Assignment(empty, empty.clone())
    # the cost in fp32, as BEVFormer's loss (mmcv `force_fp32`): under fp16 autocast the focal cost's eps (1e-12)
    # underflows and a saturated sigmoid gives log(0) = -inf
    cls_logits, bbox_preds, gt_codes = cls_logits.float(), bbox_preds.float(), gt_codes.float()
    cost = cls_weight * focal_cost(cls_logits, gt_labels) + reg_weight * box_l1_cost(
        bbox_preds, gt_codes
    )
    query_index, gt_index = hungarian_match(cost)
    order = torch.argsort(gt_index)
    return Assignment(query_index[order], gt_index[order])
