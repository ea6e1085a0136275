"""The loss functions of the alignment heads, shared by BLA and DCA (the ``objective`` key of a section).

Naming: an *objective* is one term of the alignment loss (BLA, DCA, a registered one:
:mod:`mta_plugin.objectives`); its *loss function* is one of the three here, chosen by the section's
``objective`` key (``mta.bla.objective: mse``, as the paper's ablation tables call it).

All three take two ``[M, D]`` tensors whose rows are paired (row ``m`` of ``a``
belongs with row ``m`` of ``b``) and return a scalar. As modules they share one
interface, :class:`AlignmentLoss`: ``forward(a, b) -> {"loss": scalar, "top1": scalar}``
(``top1`` is the a→b retrieval accuracy for ``clip``, zero for the others).

* :func:`squared_l2_loss` — ``mean_m ||a_m - b_m||²``: squared L2 summed over the
  embedding dimension, averaged over objects (BLA's loss in the paper).
* :func:`negative_cosine_loss` — ``-mean_m cos(a_m, b_m)``.
* :func:`clip_contrastive_loss` / :class:`ClipContrastiveLoss` — symmetric
  InfoNCE over the M objects on cosine similarities with a learnable temperature
  (DCA's loss in the paper); the other objects of the step are the negatives,
  optionally gathered across distributed ranks.

When ``M == 0`` every loss returns ``0 * (a.sum() + b.sum())``: a zero that is
still connected to every parameter upstream, so DDP sees no unused parameters.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from mta_plugin.errors import MTAConfigError, ShapeError

LOSS_FUNCTIONS = ("mse", "cosine", "clip")
"""The values of a section's ``objective`` key."""


def _check_pair(a: torch.Tensor, b: torch.Tensor, what: str) -> None:
    if a.dim() != 2 or a.shape != b.shape:
        raise ShapeError(
            f"Expected the two sides of `{what}` to be [M, D] tensors of the same shape, "
            f"got {tuple(a.shape)} and {tuple(b.shape)}"
        )


def _connected_zero(*tensors: torch.Tensor) -> torch.Tensor:
    return sum(t.sum() for t in tensors) * 0.0


def squared_l2_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``mean_m ||a_m - b_m||²``.

    Example:
        >>> squared_l2_loss(torch.tensor([[1.0, 2.0], [0.0, 0.0]]), torch.tensor([[0.0, 0.0], [3.0, 4.0]]))
        tensor(15.)
    """
    _check_pair(a, b, "squared_l2_loss")
    if a.shape[0] == 0:
        return _connected_zero(a, b)
    return (a - b).pow(2).sum(dim=-1).mean()


def negative_cosine_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``-mean_m cos(a_m, b_m)``.

    Example:
        >>> a, b = torch.tensor([[1.0, 0.0], [1.0, 1.0]]), torch.tensor([[2.0, 0.0], [0.0, 1.0]])
        >>> negative_cosine_loss(a, b)
        tensor(-0.8536)
    """
    _check_pair(a, b, "negative_cosine_loss")
    if a.shape[0] == 0:
        return _connected_zero(a, b)
    return -F.cosine_similarity(a, b, dim=-1, eps=1e-8).mean()


def gather_with_grad(x: torch.Tensor) -> tuple[torch.Tensor, int]:
    """All-gather ``x`` (rows) across ranks keeping the gradient of the local slice.

    Returns the concatenation and the row offset of the local slice. Ranks may
    hold different numbers of rows, zero included: every rank must call this
    (the same number of times) whatever its row count, or the others wait for it
    forever. Without an initialised process group this is the identity.
    """
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return x, 0
    world, rank = dist.get_world_size(), dist.get_rank()
    count = torch.tensor([x.shape[0]], device=x.device)
    counts = [torch.zeros_like(count) for _ in range(world)]
    dist.all_gather(counts, count)
    sizes = [int(c.item()) for c in counts]
    if max(sizes) == 0:  # every rank empty: all ranks see the same sizes and skip together
        return x, 0
    padded = x.new_zeros((max(sizes), *x.shape[1:]))
    padded[: x.shape[0]] = x.detach()
    parts = [torch.zeros_like(padded) for _ in range(world)]
    dist.all_gather(parts, padded)
    parts = [p[:n] for p, n in zip(parts, sizes)]
    parts[rank] = x  # the local rows keep their graph
    return torch.cat(parts, dim=0), sum(sizes[:rank])


def clip_contrastive_loss(
    a: torch.Tensor,
    b: torch.Tensor,
    logit_scale: torch.Tensor | float,
    gather: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric InfoNCE on cosine similarities.

    ``logits = scale · â bᵀ`` with unit-normalised rows; the loss is the mean of
    the row-wise (a→b) and column-wise (b→a) cross-entropies with the diagonal
    as target. With ``gather=True`` the other ranks' rows are extra negatives.

    Returns:
        ``(loss, top1)`` where ``top1`` is the a→b retrieval accuracy of the local rows.

    Example:
        >>> a = torch.eye(2); loss, acc = clip_contrastive_loss(a, a, logit_scale=1.0)
        >>> round(loss.item(), 4), acc.item()
        (0.3133, 1.0)
    """
    _check_pair(a, b, "clip_contrastive_loss")
    if a.shape[0] == 0:
        if gather:
            # The other ranks gather this rank's rows: take part with zero rows, or they hang.
            gather_with_grad(a)
            gather_with_grad(b)
        zero = _connected_zero(a, b) + _connected_zero(torch.as_tensor(logit_scale))
        return zero, a.new_zeros(())
    a_n = F.normalize(a, dim=-1, eps=1e-8)
    b_n = F.normalize(b, dim=-1, eps=1e-8)
    offset = 0
    a_all, b_all = a_n, b_n
    if gather:
        a_all, offset = gather_with_grad(a_n)
        b_all, _ = gather_with_grad(b_n)
    targets = torch.arange(a.shape[0], device=a.device) + offset
    logits_ab = logit_scale * a_n @ b_all.t()
    logits_ba = logit_scale * b_n @ a_all.t()
    loss = 0.5 * (F.cross_entropy(logits_ab, targets) + F.cross_entropy(logits_ba, targets))
    top1 = (logits_ab.argmax(dim=-1) == targets).float().mean()
    return loss, top1.detach()


class AlignmentLoss(nn.Module):
    """The interface of every loss function: ``forward(a, b) -> {"loss": scalar, "top1": scalar}``.

    ``a`` and ``b`` are ``[M, D]`` with paired rows; ``loss`` carries the gradient, ``top1`` is detached.

    Example:
        >>> out = STATELESS_LOSSES["mse"](torch.ones(2, 3), torch.zeros(2, 3))
        >>> sorted(out), out["loss"].item(), out["top1"].item()
        (['loss', 'top1'], 3.0, 0.0)
    """

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError


class SquaredL2Loss(AlignmentLoss):
    """:func:`squared_l2_loss` as an :class:`AlignmentLoss` (no parameters, ``top1`` zero)."""

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> dict[str, torch.Tensor]:
        loss = squared_l2_loss(a, b)
        return {"loss": loss, "top1": loss.new_zeros(())}


class NegativeCosineLoss(AlignmentLoss):
    """:func:`negative_cosine_loss` as an :class:`AlignmentLoss` (no parameters, ``top1`` zero)."""

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> dict[str, torch.Tensor]:
        loss = negative_cosine_loss(a, b)
        return {"loss": loss, "top1": loss.new_zeros(())}


class ClipContrastiveLoss(AlignmentLoss):
    """CLIP loss with a learnable temperature.

    The temperature is stored as ``log(1/τ)`` (init ``τ = 0.07``); the scale
    ``exp(·)`` is clamped at ``max_logit_scale = 100`` as in CLIP.

    ``logit_scale`` is a one-element vector, not a 0-d tensor: FSDP (both
    ``FullyShardedDataParallel`` and ``fully_shard``) refuses scalar parameters.

    Example:
        >>> loss_fn = ClipContrastiveLoss()
        >>> round(loss_fn.logit_scale.exp().item(), 3), tuple(loss_fn.logit_scale.shape)
        (14.286, (1,))
    """

    def __init__(
        self,
        temperature_init: float = 0.07,
        max_logit_scale: float = 100.0,
        learnable_temperature: bool = True,
        gather_distributed: bool = False,
    ) -> None:
        super().__init__()
        if not temperature_init > 0:
            raise MTAConfigError(f"Expected `temperature_init` > 0, got {temperature_init}")
        init = torch.tensor([math.log(1.0 / temperature_init)])
        self.logit_scale = nn.Parameter(init, requires_grad=learnable_temperature)
        self.max_logit_scale = max_logit_scale
        self.gather_distributed = gather_distributed

    def scale(self) -> torch.Tensor:
        """The clamped scale ``exp(logit_scale)`` as a 0-d tensor."""
        return self.logit_scale.exp().clamp(max=self.max_logit_scale).squeeze(0)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> dict[str, torch.Tensor]:
        loss, top1 = clip_contrastive_loss(a, b, self.scale(), gather=self.gather_distributed)
        return {"loss": loss, "top1": top1}


STATELESS_LOSSES: dict[str, AlignmentLoss] = {"mse": SquaredL2Loss(), "cosine": NegativeCosineLoss()}
"""One shared module per loss function without parameters (what a head without the CLIP temperature calls)."""


def check_objective(objective: str, where: str) -> str:
    """``objective`` (a loss function's name, the value of a section's ``objective`` key) if it is one of
    :data:`LOSS_FUNCTIONS`; else :class:`MTAConfigError` naming ``where``."""
    if objective not in LOSS_FUNCTIONS:
        raise MTAConfigError(f"Expected `{where}` to be one of {LOSS_FUNCTIONS}, got {objective!r}")
    return objective
