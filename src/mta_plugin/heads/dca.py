"""DCA — Detection-Captioning Alignment.

N learnable prompt tokens ``P ∈ R^{N×D}`` are shared by both sides. The
detection side embeds ``x_det = [Φ^cls(ĉ), Φ^box(b̂)]`` (each ``D/2``), the
captioning side ``x_cap = Φ^cap(ô)``, where ô is the object's caption logits
reduced by a masked mean over its caption tokens. Both are pooled over the
prompts by attention, ``p = Σ_i softmax_i(x · p_i) p_i``, and the two pooled
vectors are aligned with a CLIP contrastive loss (``mse`` and ``cosine`` are the
ablations). Nothing is detached: gradients reach the detector and the captioner
through ĉ, b̂ and ô.

Φ^cap has two forms (``caption_projection``):

* ``"output_embedding"`` (what ``mta.dca.caption_projection: auto`` builds when the LM exposes its output
  embedding ``W_out [V, H]``): ``x_cap = MLP(LN_H(LN_V(ô̄) · W_out) / √H)``: the layer-normed token-mean logits
  ô̄ are projected through the LM's own output embedding (detached: DCA trains the logits, not W_out, through
  this route; held by reference, never owned) to the LM width H, layer-normed again (no parameters), scaled to
  unit norm and mapped H → D by a small MLP. Logits are linear in the LM's hidden state, ``ô_t = W_out h_t``, so
  this is a fixed linear image of the mean hidden state (``W_outᵀW_out h̄`` up to the layer norms), at O(M·V·H)
  and without an ``[M, T, V]`` temporary. No trainable weight is V wide, and the unit-norm input keeps an Adam
  step's change of the output at ~lr·√H (not ~lr·V, nor ~lr·H).
* ``"low_rank"``: ``MLP(LN_V(ô̄))`` with a factorised first layer ``V → rank``. At real vocabularies its output
  norm grows ~lr·V per Adam step, the prompt attention collapses (``DCAOutput.attention_entropy`` → 0) and DCA
  stops learning (``benchmarks/bench_dca_caption_projection.py``); kept for LMs that expose no output embedding.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Union

import torch
from torch import nn

from mta_plugin.errors import MTAConfigError, ShapeError
from mta_plugin.heads._config import config_kwargs
from mta_plugin.heads._mlp import projection_mlp
from mta_plugin.heads._precision import no_autocast
from mta_plugin.losses import STATELESS_LOSSES, AlignmentLoss, ClipContrastiveLoss, check_objective


def masked_mean_over_tokens(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``logits [M, T, V]`` over the positions where ``mask [M, T]`` is True → ``[M, V]``.

    Computed as one batched matrix product, so no ``[M, T, V]`` temporary is made.
    Rows with an empty mask give zeros.

    Example:
        >>> lg = torch.arange(12.0).view(1, 3, 4)
        >>> masked_mean_over_tokens(lg, torch.tensor([[True, False, True]]))
        tensor([[4., 5., 6., 7.]])
    """
    if logits.dim() != 3 or mask.shape != logits.shape[:2]:
        raise ShapeError(
            f"Expected caption logits [M, T, V] and a token mask [M, T], got "
            f"{tuple(logits.shape)} and {tuple(mask.shape)}"
        )
    weights = mask.to(logits.dtype)
    counts = weights.sum(dim=1, keepdim=True).clamp_min(1.0)
    summed = torch.bmm((weights / counts).unsqueeze(1), logits).squeeze(1)
    return summed


class PromptPool(nn.Module):
    """Attention pooling over N learnable prompts: ``Σ_i softmax_i(x · p_i) p_i``.

    Example:
        >>> pool = PromptPool(num_prompts=2, dim=2)
        >>> with torch.no_grad(): _ = pool.prompts.copy_(torch.eye(2))
        >>> pool(torch.tensor([[0.0, 0.0]]))
        tensor([[0.5000, 0.5000]], grad_fn=<MmBackward0>)
    """

    def __init__(self, num_prompts: int, dim: int, init_std: float = 0.02) -> None:
        super().__init__()
        if num_prompts < 1:
            raise MTAConfigError(f"Expected `dca.num_prompts` >= 1, got {num_prompts}")
        self.prompts = nn.Parameter(torch.randn(num_prompts, dim) * init_std)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(x @ self.prompts.t(), dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.attention(x) @ self.prompts


CAPTION_PROJECTIONS = ("output_embedding", "low_rank")


class WeightRef:
    """A reference to another module's weight, read at every call and never owned.

    DCA's ``output_embedding`` projection uses the LM's ``W_out`` without making it a parameter or buffer of
    the head: no ``mta.*`` checkpoint key, no second entry in the optimizer, nothing left behind by
    :meth:`mta_plugin.core.MTA.detach`. The owner module is held (not the tensor), so ``model.to(device)``,
    dtype casts and a re-assigned ``weight`` are seen at the next forward; ``copy.deepcopy`` of the whole
    model maps the reference to the copy's module.

    Args:
        owner: the module holding the weight (e.g. the LM's ``lm_head``).
        name: the attribute of ``owner`` (``"weight"``).
        path: the dotted parameter path relative to the model, for messages.

    Example:
        >>> lin = nn.Linear(3, 5, bias=False)
        >>> ref = WeightRef(lin, "weight", "lm_head.weight")
        >>> ref().shape, ref.path
        (torch.Size([5, 3]), 'lm_head.weight')
    """

    def __init__(self, owner: nn.Module, name: str = "weight", path: str = "") -> None:
        self.owner, self.name, self.path = owner, name, path or name

    def __call__(self) -> torch.Tensor:
        value = getattr(self.owner, self.name)
        if not isinstance(value, torch.Tensor):
            raise ShapeError(f"Expected `{self.path}` to be a tensor [V, H], got {type(value).__name__}")
        return value

    def __repr__(self) -> str:
        return f"WeightRef({self.path!r})"


class _FixedTensor:
    """A tensor given directly as the output embedding (standalone use of the head; tests, benchmarks)."""

    def __init__(self, tensor: torch.Tensor) -> None:
        self.tensor, self.path = tensor, "output_embedding"

    def __call__(self) -> torch.Tensor:
        return self.tensor


OutputEmbedding = Union[WeightRef, Callable[[], torch.Tensor], torch.Tensor]  # noqa: UP007


def project_through_output_embedding(
    features: torch.Tensor, w_out: torch.Tensor, normalize_vocab: bool = True
) -> torch.Tensor:
    """``LN_H(LN_V(features) @ w_out.detach()) / √H``: token-mean logits ``[M, V]`` → LM-width features ``[M, H]``.

    The product runs in ``w_out``'s dtype (no fp32 copy of a bf16 ``[V, H]`` matrix per step) and the result
    comes back in ``features``' dtype. ``w_out`` is detached: the gradient reaches ``features`` (the logits),
    never ``w_out`` through this route. Both layer norms have no parameters (eps 1e-5). The ``1/√H`` gives the
    result unit norm: Adam moves each of the H input weights of the next layer by about the learning rate per
    step, so its output moves by ~lr·Σ|x_i|, which is lr·H for a layer-normed x and collapses the prompt
    attention at a real LM width (H = 2,048: held-out top-1 0.28 without the scale, 1.00 with it, on
    ``benchmarks/bench_dca_caption_projection.py``); with unit norm it moves by ~lr·√H.

    Example:
        >>> w = torch.eye(4)[:, :2]                      # V = 4, H = 2
        >>> project_through_output_embedding(torch.tensor([[1.0, 3.0, 0.0, 0.0]]), w)
        tensor([[-0.7071,  0.7071]])
    """
    if features.dim() != 2 or w_out.dim() != 2 or w_out.shape[0] != features.shape[1]:
        raise ShapeError(
            f"Expected token-mean logits [M, V] and an output embedding [V, H] with the same V, got "
            f"{tuple(features.shape)} and {tuple(w_out.shape)}"
        )
    x = nn.functional.layer_norm(features, features.shape[-1:]) if normalize_vocab else features
    w = w_out.detach()
    h = (x.to(w.dtype) @ w).to(features.dtype) if w.dtype != x.dtype and w.is_floating_point() else x @ w
    return nn.functional.layer_norm(h, h.shape[-1:]) * h.shape[-1] ** -0.5


def attention_entropy(attention: torch.Tensor) -> torch.Tensor:
    """Mean entropy (nats) of the rows of an attention ``[M, N]``: ln N when uniform, 0 when collapsed."""
    if attention.numel() == 0:
        return attention.new_zeros(())
    return (attention * -attention.clamp_min(1e-12).log()).sum(dim=-1).mean()  # each term >= 0: no -0.0


@dataclass
class DCAOutput:
    """Loss and detached diagnostics of one DCA step.

    ``attention_entropy`` is the caption side's mean prompt-attention entropy (nats; ln N uniform, 0 when every
    object pools to one prompt — the collapse that silences DCA at real vocabularies), ``attention_entropy_det``
    the detection side's.
    """

    loss: torch.Tensor
    top1: torch.Tensor
    num_objects: int
    attention_entropy: torch.Tensor | None = None
    attention_entropy_det: torch.Tensor | None = None


class DCAHead(nn.Module):
    """Φ^cls, Φ^box, Φ^cap, the shared prompts and the DCA objective.

    Args:
        num_classes: width of the class scores ĉ (10 for nuScenes).
        box_dim: width of the box code b̂ (10 for BEVFormer).
        caption_dim: width of the caption logits ô (the LM vocabulary size V: 32,000 to 128,256 for real LLMs).
        dim: D, the prompt width; Φ^cls and Φ^box each give D/2 (D must be even).
        num_prompts: N.
        hidden_dim, num_layers: shape of the Φ MLPs (``hidden_dim=None``: ``max(in, out)`` for Φ^cls and Φ^box).
        caption_hidden_dim: hidden width of Φ^cap (``None``: ``hidden_dim`` if given, else D). Never
            ``max(in, out)``: that is a V × V layer (16.5 B parameters at V = 128,256).
        caption_projection: ``"low_rank"`` (Φ^cap = MLP over V with the ``caption_rank`` first layer) or
            ``"output_embedding"`` (Φ^cap = MLP over ``LN_H(LN_V(ô̄) @ W_out) / √H``: see the module docstring;
            needs ``output_embedding``). The default stays ``"low_rank"`` here because a bare head knows no LM;
            :class:`mta_plugin.core.MTA` picks ``"output_embedding"`` whenever it finds ``W_out``.
        output_embedding: the LM's output embedding ``W_out [V, H]``: a :class:`WeightRef` (read at every
            forward, never owned), a callable returning the tensor, or a tensor (held as given). Only for
            ``caption_projection="output_embedding"``.
        caption_rank: ``low_rank`` only: rank r of Φ^cap's first layer, ``Linear(V, r, bias=False)`` before the
            MLP, so Φ^cap costs ``V·r`` (8.2 M parameters at V = 128,256, r = 64) instead of ``V·hidden``;
            ``None``: a full-width first layer ``Linear(V, hidden)``.
        caption_norm: ``"layernorm"`` (default) normalises the token-reduced logits over the vocabulary (zero mean,
            unit variance, no parameters) before Φ^cap (``output_embedding``: before the product with W_out; the
            layer norm over H after it is always applied); ``"none"`` feeds them as they are. LM logits carry a large
            offset shared by every token (softmax ignores it) that dominates a linear layer of the raw logits:
            on ``benchmarks/bench_dca_caption_projection.py`` the raw-logit heads stay near chance where the
            normalised ones align (see docs/design.md, the mathematics).
        objective: ``"clip"`` (paper), ``"mse"`` or ``"cosine"``.
        temperature_init, max_logit_scale, gather_distributed: CLIP loss settings.
        cls_activation: ``"none"`` (use ĉ as given), ``"sigmoid"`` or ``"softmax"``.

    Example:
        >>> head = DCAHead(num_classes=10, box_dim=10, caption_dim=50, dim=8, num_prompts=4)
        >>> out = head(torch.randn(3, 10), torch.randn(3, 10), torch.randn(3, 50))
        >>> out.loss.shape, out.num_objects
        (torch.Size([]), 3)
    """

    def __init__(
        self,
        num_classes: int,
        box_dim: int,
        caption_dim: int,
        dim: int = 256,
        num_prompts: int = 16,
        hidden_dim: int | None = None,
        num_layers: int = 2,
        objective: str = "clip",
        temperature_init: float = 0.07,
        max_logit_scale: float = 100.0,
        gather_distributed: bool = False,
        cls_activation: str = "none",
        caption_hidden_dim: int | None = None,
        caption_rank: int | None = 64,
        caption_norm: str = "layernorm",
        caption_projection: str = "low_rank",
        output_embedding: OutputEmbedding | None = None,
    ) -> None:
        super().__init__()
        self.objective = check_objective(objective, "dca.objective")
        if dim < 2 or dim % 2:
            raise MTAConfigError(f"Expected `dca.dim` to be an even int >= 2, got {dim}")
        if cls_activation not in ("none", "sigmoid", "softmax"):
            raise MTAConfigError(
                f"Expected `dca.cls_activation` to be one of ('none', 'sigmoid', 'softmax'), got {cls_activation!r}"
            )
        if caption_norm not in ("layernorm", "none"):
            raise MTAConfigError(
                f"Expected `dca.caption_norm` to be one of ('layernorm', 'none'), got {caption_norm!r}"
            )
        if caption_projection not in CAPTION_PROJECTIONS:
            raise MTAConfigError(
                f"Expected `dca.caption_projection` to be one of {CAPTION_PROJECTIONS}, got {caption_projection!r}"
            )
        self.caption_norm = caption_norm
        self.caption_projection = caption_projection
        self.num_classes, self.box_dim, self.caption_dim = num_classes, box_dim, caption_dim
        self.cls_activation = cls_activation
        half = dim // 2
        self.cls_proj = projection_mlp(num_classes, half, hidden_dim, num_layers, "dca.cls_proj")
        self.box_proj = projection_mlp(box_dim, half, hidden_dim, num_layers, "dca.box_proj")
        cap_hidden = caption_hidden_dim or hidden_dim or dim
        self.output_embedding: Callable[[], torch.Tensor] | None = None
        if caption_projection == "output_embedding":
            if output_embedding is None:
                raise MTAConfigError(
                    "Expected `dca.output_embedding` (the LM's output embedding W_out [V, H]) for "
                    "`dca.caption_projection: output_embedding`, got None"
                )
            # a plain attribute holding a reference object: nn.Module registers nothing (no parameter, buffer
            # or state_dict key), so W_out stays the LM's alone
            self.output_embedding = (
                _FixedTensor(output_embedding) if isinstance(output_embedding, torch.Tensor) else output_embedding
            )
            self.lm_width = self._w_out().shape[1]
            self.cap_proj = projection_mlp(self.lm_width, dim, cap_hidden, num_layers, "dca.cap_proj")
        else:
            if output_embedding is not None:
                raise MTAConfigError(
                    "Expected no `dca.output_embedding` with `dca.caption_projection: low_rank` (it would be unused)"
                )
            self.cap_proj = projection_mlp(caption_dim, dim, cap_hidden, num_layers, "dca.cap_proj", rank=caption_rank)
        self.prompts = PromptPool(num_prompts, dim)
        # the CLIP loss holds the learnable temperature (checkpoint key `clip.logit_scale`); mse and cosine hold nothing
        self.clip = (
            ClipContrastiveLoss(temperature_init, max_logit_scale, gather_distributed=gather_distributed)
            if objective == "clip"
            else None
        )

    @classmethod
    def from_config(cls, config: Any, **given: Any) -> DCAHead:
        """The head of a :class:`~mta_plugin.config.DCAConfig` (its fields named like the arguments); ``given`` wins.

        ``given`` holds what the config does not settle: the widths, the resolved ``caption_projection``
        (the config's ``auto`` is no head choice) and the ``output_embedding`` reference.
        """
        return cls(**config_kwargs(cls, config, **given))

    @property
    def loss_fn(self) -> AlignmentLoss:
        """The objective as an :class:`~mta_plugin.losses.AlignmentLoss`."""
        return self.clip if self.clip is not None else STATELESS_LOSSES[self.objective]

    def _check(self, name: str, x: torch.Tensor, width: int, rows: int) -> None:
        if x.dim() != 2 or x.shape != (rows, width):
            raise ShapeError(f"Expected DCA `{name}` of shape [{rows}, {width}], got {tuple(x.shape)}")

    def _w_out(self) -> torch.Tensor:
        """The output embedding ``[V, H]``, read now from its owner; its V checked against ``caption_dim``."""
        assert self.output_embedding is not None
        w = self.output_embedding()
        path = getattr(self.output_embedding, "path", "dca.output_embedding")
        if w.dim() != 2 or w.shape[0] != self.caption_dim:
            raise ShapeError(
                f"Expected the output embedding `{path}` to be [V, H] with V = {self.caption_dim} (the caption "
                f"logits' width), got {tuple(w.shape)}"
            )
        if getattr(self, "lm_width", None) not in (None, w.shape[1]):
            raise ShapeError(f"Expected the output embedding `{path}` to keep H = {self.lm_width}, got {w.shape[1]}")
        return w

    def detection_input(self, cls_scores: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        """``x_det = [Φ^cls(ĉ), Φ^box(b̂)]`` for ``cls_scores [M, C]`` and ``boxes [M, box_dim]``."""
        dtype = self.prompts.prompts.dtype
        c = cls_scores.to(dtype)
        if self.cls_activation == "sigmoid":
            c = c.sigmoid()
        elif self.cls_activation == "softmax":
            c = c.softmax(dim=-1)
        return torch.cat([self.cls_proj(c), self.box_proj(boxes.to(dtype))], dim=-1)

    def caption_input(self, caption_features: torch.Tensor) -> torch.Tensor:
        """``x_cap = Φ^cap(ô̄)`` for token-reduced caption logits ``[M, caption_dim]``."""
        x = caption_features.to(self.prompts.prompts.dtype)
        if self.caption_projection == "output_embedding":
            x = project_through_output_embedding(x, self._w_out(), self.caption_norm == "layernorm")
        elif self.caption_norm == "layernorm":
            x = nn.functional.layer_norm(x, x.shape[-1:])
        return self.cap_proj(x)

    def embed_detection(self, cls_scores: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        """``p_det`` for ``cls_scores [M, C]`` and ``boxes [M, box_dim]``."""
        return self.prompts(self.detection_input(cls_scores, boxes))

    def embed_caption(self, caption_features: torch.Tensor) -> torch.Tensor:
        """``p_cap`` for token-reduced caption logits ``[M, caption_dim]``."""
        return self.prompts(self.caption_input(caption_features))

    def forward(
        self, cls_scores: torch.Tensor, boxes: torch.Tensor, caption_features: torch.Tensor
    ) -> DCAOutput:
        """Rows paired: ``cls_scores [M, C]``, ``boxes [M, box_dim]``, ``caption_features [M, caption_dim]``.

        Inputs of any float dtype are cast to the head's parameter dtype and the head runs with autocast
        disabled (see :mod:`mta_plugin.heads._precision`); the loss has the parameters' dtype.
        """
        rows = cls_scores.shape[0] if cls_scores.dim() == 2 else -1
        self._check("cls_scores", cls_scores, self.num_classes, rows)
        self._check("boxes", boxes, self.box_dim, rows)
        self._check("caption_features", caption_features, self.caption_dim, rows)
        with no_autocast(cls_scores.device):  # fp32 head under bf16 autocast: see heads/_precision.py
            x_det, x_cap = self.detection_input(cls_scores, boxes), self.caption_input(caption_features)
            a_det, a_cap = self.prompts.attention(x_det), self.prompts.attention(x_cap)
            out = self._align(a_det @ self.prompts.prompts, a_cap @ self.prompts.prompts, rows)
            with torch.no_grad():
                out.attention_entropy = attention_entropy(a_cap)
                out.attention_entropy_det = attention_entropy(a_det)
            return out

    def _align(self, p_det: torch.Tensor, p_cap: torch.Tensor, rows: int) -> DCAOutput:
        out = self.loss_fn(p_det, p_cap)
        return DCAOutput(loss=out["loss"], top1=out["top1"], num_objects=rows)
