"""Detection losses of the reference head: sigmoid focal loss and weighted L1 box loss."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sigmoid_focal_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
    avg_factor: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Sigmoid focal loss (Lin et al. 2017), summed and divided by ``avg_factor``.

    ``FL = -alpha_t (1 - p_t)^gamma log(p_t)`` per element, with ``p_t = p`` where the target
    is 1 and ``1 - p`` where it is 0, and ``alpha_t`` likewise ``alpha`` / ``1 - alpha``.

    Args:
        logits: any shape.
        targets: same shape, values in {0, 1} (one-hot; background rows are all zero).
        alpha: balance of positives.
        gamma: focusing exponent.
        avg_factor: divisor of the sum (BEVFormer: the number of matched queries, at least 1).

    Returns:
        Scalar loss.

    Example:
        >>> x = torch.tensor([0.0]); t = torch.tensor([1.0])
        >>> round(sigmoid_focal_loss(x, t).item(), 6)  # 0.25 * 0.5**2 * log 2
        0.043322
    """
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (alpha_t * (1 - p_t).pow(gamma) * ce).sum() / avg_factor


def weighted_l1_loss(
    preds: torch.Tensor,
    targets: torch.Tensor,
    code_weights: torch.Tensor,
    avg_factor: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Sum of ``code_weights * |preds - targets|`` over finite targets, divided by ``avg_factor``.

    Non-finite target values (nuScenes' unknown velocities are NaN) are ignored, as BEVFormer's
    ``isnotnan`` mask does.

    Args:
        preds: ``[K, D]`` predicted box codes of matched queries.
        targets: ``[K, D]`` GT box codes.
        code_weights: ``[D]`` per-dimension weights (BEVFormer: 1 x 8, then 0.2 for vx, vy).
        avg_factor: divisor (number of matched queries, at least 1).

    Returns:
        Scalar loss.
    """
    finite = torch.isfinite(targets)
    diff = (preds - torch.where(finite, targets, preds.detach())).abs()
    return (diff * code_weights * finite.to(preds.dtype)).sum() / avg_factor
