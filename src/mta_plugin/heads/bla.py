"""BLA — BEV-Language Alignment.

``L_BLA = mean_m ||Φ^Q(q_ℓ,m) − T(o_m)||²``: the Q-Former object token at the
output of block ℓ, projected by a trainable MLP Φ^Q, regressed onto the frozen
text encoder's embedding of the object's ground-truth caption. The ``cosine``
and ``clip`` objectives are the paper's ablations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mta_plugin.errors import ShapeError
from mta_plugin.heads._mlp import projection_mlp
from mta_plugin.heads._precision import no_autocast
from mta_plugin.losses import (
    ClipContrastiveLoss,
    check_objective,
    negative_cosine_loss,
    squared_l2_loss,
)


@dataclass
class BLAOutput:
    """Loss and detached diagnostics of one BLA step."""

    loss: torch.Tensor
    cosine: torch.Tensor
    num_objects: int


class BLAHead(nn.Module):
    """Φ^Q and the BLA objective.

    Args:
        in_dim: width of the Q-Former token (768 in TOD3Cap).
        text_dim: width of the text embedding (384 for MiniLM, 512 for CLIP ViT-B).
        hidden_dim: hidden width of Φ^Q (default ``max(in_dim, text_dim)``).
        num_layers: number of linear layers in Φ^Q.
        objective: ``"mse"`` (paper), ``"cosine"`` or ``"clip"``.
        temperature_init: initial CLIP temperature for the ``clip`` objective.

    Example:
        >>> head = BLAHead(in_dim=8, text_dim=4)
        >>> out = head(torch.randn(3, 8), torch.randn(3, 4))
        >>> out.loss.shape, out.num_objects
        (torch.Size([]), 3)
    """

    def __init__(
        self,
        in_dim: int,
        text_dim: int,
        hidden_dim: int | None = None,
        num_layers: int = 2,
        objective: str = "mse",
        temperature_init: float = 0.07,
    ) -> None:
        super().__init__()
        self.objective = check_objective(objective, "bla.objective")
        self.in_dim, self.text_dim = in_dim, text_dim
        self.proj = projection_mlp(in_dim, text_dim, hidden_dim, num_layers, "bla.proj")
        self.clip = ClipContrastiveLoss(temperature_init) if objective == "clip" else None

    def forward(self, object_tokens: torch.Tensor, text_embeddings: torch.Tensor) -> BLAOutput:
        """``object_tokens`` ``[M, in_dim]`` and ``text_embeddings`` ``[M, text_dim]``, rows paired.

        Inputs of any float dtype are cast to the head's parameter dtype and the head runs with autocast
        disabled (see :mod:`mta_plugin.heads._precision`); the loss has the parameters' dtype.
        """
        if object_tokens.dim() != 2 or object_tokens.shape[-1] != self.in_dim:
            raise ShapeError(
                f"Expected BLA object tokens of shape [M, {self.in_dim}], got {tuple(object_tokens.shape)}"
            )
        if text_embeddings.shape != (object_tokens.shape[0], self.text_dim):
            raise ShapeError(
                f"Expected BLA text embeddings of shape [{object_tokens.shape[0]}, {self.text_dim}], "
                f"got {tuple(text_embeddings.shape)}"
            )
        with no_autocast(object_tokens.device):  # fp32 head under bf16 autocast: see heads/_precision.py
            return self._forward(object_tokens, text_embeddings)

    def _forward(self, object_tokens: torch.Tensor, text_embeddings: torch.Tensor) -> BLAOutput:
        projected = self.proj(object_tokens.to(self.proj_dtype))
        target = text_embeddings.to(device=projected.device, dtype=projected.dtype).detach()
        if self.objective == "mse":
            loss = squared_l2_loss(projected, target)
        elif self.objective == "cosine":
            loss = negative_cosine_loss(projected, target)
        else:
            assert self.clip is not None
            loss, _ = self.clip(projected, target)
        if self.clip is not None and projected.shape[0] == 0:
            loss = loss + 0.0 * self.clip.logit_scale
        with torch.no_grad():
            cos = F.cosine_similarity(projected, target, dim=-1).mean() if len(projected) else loss.new_zeros(())
        return BLAOutput(loss=loss, cosine=cos.detach(), num_objects=int(projected.shape[0]))

    @property
    def proj_dtype(self) -> torch.dtype:
        return next(self.proj.parameters()).dtype
