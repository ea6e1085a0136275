"""BLA — BEV-Language Alignment.

``L_BLA = mean_m ||Φ^Q(q_ℓ,m) − T(o_m)||²``: the Q-Former object token at the
output of block ℓ, projected by a trainable MLP Φ^Q, regressed onto the frozen
text encoder's embedding of the object's ground-truth caption. The ``cosine``
and ``clip`` objectives are the paper's ablations.

Two choices the paper leaves open decide whether BLA helps or starves the captioner
(measured on the reference stack):

* **the scale of q_ℓ.** A Q-Former token carrying a box code in metres has a norm of
  ~50 (TOD3Cap's ``bbox_query = Linear(10, 768)`` alike); Φ^Q's output then starts at
  ~24 against a unit-norm text target, the first ``L_BLA`` is ~600 against an LM loss
  of ~5, and BLA's gradient fills Adam's second moment in the Q-Former 40-70× above
  the LM's. ``input_norm="layernorm"`` (default) normalises q_ℓ over its width with a
  parameter-free layer norm before Φ^Q, so the head sees the same scale on any stack.
* **Φ^Q's initialisation.** ``init="auto"`` (default) zero-initialises Φ^Q's last
  layer for the ``mse`` objective: the first ``L_BLA`` is exactly ``mean ||T||²``
  (1 for a unit-norm encoder) and the gradient into the stack starts at zero and grows
  only as Φ^Q learns a map worth following. The ``cosine`` and ``clip`` objectives
  normalise Φ^Q's output, which has no gradient at zero: they keep the default init.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from mta_plugin.errors import MTAConfigError, ShapeError
from mta_plugin.heads._config import config_kwargs
from mta_plugin.heads._mlp import projection_mlp
from mta_plugin.heads._precision import no_autocast
from mta_plugin.losses import STATELESS_LOSSES, AlignmentLoss, ClipContrastiveLoss, check_objective

INPUT_NORMS = ("layernorm", "none")
INITS = ("auto", "zero_last", "default")
CONTROLS = ("none", "permuted_targets", "stop_gradient")
"""``mta.bla.control``: negative controls of the mechanism (:mod:`mta_plugin.objectives.bla`)."""


def check_bla_options(input_norm: str, init: str, objective: str, where: str = "bla", control: str = "none") -> None:
    """Raise :class:`MTAConfigError` for an unknown ``input_norm`` / ``init`` / ``control``, or ``zero_last``
    without ``mse``.

    Example:
        >>> check_bla_options("layernorm", "auto", "clip")
    """
    if input_norm not in INPUT_NORMS:
        raise MTAConfigError(f"Expected `{where}.input_norm` to be one of {INPUT_NORMS}, got {input_norm!r}")
    if init not in INITS:
        raise MTAConfigError(f"Expected `{where}.init` to be one of {INITS}, got {init!r}")
    if control not in CONTROLS:
        raise MTAConfigError(f"Expected `{where}.control` to be one of {CONTROLS}, got {control!r}")
    if init == "zero_last" and objective != "mse":
        raise MTAConfigError(
            f"Expected `{where}.init: zero_last` only with `{where}.objective: mse`, got objective {objective!r}: "
            "the cosine and clip objectives normalise Φ^Q's output, which has no gradient at zero. "
            "HINT: `init: auto`."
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
        input_norm: ``"layernorm"`` (default: parameter-free layer norm of q_ℓ before Φ^Q) or ``"none"``.
        init: ``"auto"`` (zero last layer for ``mse``, PyTorch's default otherwise), ``"zero_last"`` or
            ``"default"``.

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
        input_norm: str = "layernorm",
        init: str = "auto",
    ) -> None:
        super().__init__()
        self.objective = check_objective(objective, "bla.objective")
        check_bla_options(input_norm, init, objective, "bla")
        self.in_dim, self.text_dim = in_dim, text_dim
        self.input_norm = input_norm
        self.proj = projection_mlp(in_dim, text_dim, hidden_dim, num_layers, "bla.proj")
        if init == "zero_last" or (init == "auto" and objective == "mse"):
            last = [m for m in self.proj.modules() if isinstance(m, nn.Linear)][-1]
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        # the CLIP loss holds the learnable temperature (checkpoint key `clip.logit_scale`); mse and cosine hold nothing
        self.clip = ClipContrastiveLoss(temperature_init) if objective == "clip" else None

    @classmethod
    def from_config(cls, config: Any, in_dim: int, text_dim: int) -> BLAHead:
        """The head of a :class:`~mta_plugin.config.BLAConfig` (fields named like the arguments), at these widths."""
        return cls(**config_kwargs(cls, config, in_dim=in_dim, text_dim=text_dim))

    @property
    def loss_fn(self) -> AlignmentLoss:
        """The objective as an :class:`~mta_plugin.losses.AlignmentLoss`."""
        return self.clip if self.clip is not None else STATELESS_LOSSES[self.objective]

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
        tokens = object_tokens.to(self.proj_dtype)
        if self.input_norm == "layernorm":
            tokens = F.layer_norm(tokens, tokens.shape[-1:])
        projected = self.proj(tokens)
        target = text_embeddings.to(device=projected.device, dtype=projected.dtype).detach()
        loss = self.loss_fn(projected, target)["loss"]
        with torch.no_grad():
            cos = F.cosine_similarity(projected, target, dim=-1).mean() if len(projected) else loss.new_zeros(())
        return BLAOutput(loss=loss, cosine=cos.detach(), num_objects=int(projected.shape[0]))

    @property
    def proj_dtype(self) -> torch.dtype:
        return next(self.proj.parameters()).dtype
