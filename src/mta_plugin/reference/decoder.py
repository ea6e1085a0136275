"""DETR-style object decoder over the BEV, shaped like BEVFormer's ``DetectionTransformerDecoder``.

Each layer is post-norm: self-attention among the object queries, cross-attention to the BEV,
FFN. The cross-attention is single-scale deformable attention (BEVFormer's
``CustomMSDeformableAttention`` with one level): each query predicts ``num_points`` sampling
offsets per head around its reference point and attention weights over them, and the BEV value
map is sampled bilinearly with ``grid_sample``. With box refinement (BEVFormer's
``with_box_refine=True``) the reference points are updated after every layer from that layer's
regression branch, detached, as in BEVFormer.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from mta_plugin.errors import MTAConfigError


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Numerically safe ``log(x / (1 - x))`` for ``x`` in [0, 1].

    Example:
        >>> inverse_sigmoid(torch.tensor([0.5, 0.0])).round(decimals=2)
        tensor([  0.0000, -11.5100])
    """
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp_min(eps) / (1.0 - x).clamp_min(eps))


class DeformableBEVAttention(nn.Module):
    """Single-scale deformable attention from object queries to a BEV feature map.

    Args:
        embed_dims: channels of queries and BEV.
        num_heads: attention heads (``embed_dims`` must divide by it).
        num_points: sampling points per head and query.
    """

    def __init__(self, embed_dims: int, num_heads: int = 4, num_points: int = 4) -> None:
        super().__init__()
        if embed_dims % num_heads:
            raise MTAConfigError(
                f"Expected `embed_dims` to be divisible by `num_heads`, got {embed_dims} and "
                f"{num_heads}"
            )
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.num_points = num_points
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # Deformable-DETR initialisation: offsets start on rays in num_heads directions,
        # point k of a head at distance k + 1 (in BEV cells), uniform attention weights.
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.num_heads, dtype=torch.float32) * (2.0 * math.pi / self.num_heads)
        rays = torch.stack([angles.cos(), angles.sin()], dim=-1)
        rays = rays / rays.abs().max(dim=-1, keepdim=True).values
        steps = torch.arange(1, self.num_points + 1, dtype=torch.float32).view(1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_((rays.unsqueeze(1) * steps).reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(
        self,
        query: torch.Tensor,
        reference_points: torch.Tensor,
        bev: torch.Tensor,
        bev_hw: tuple[int, int],
    ) -> torch.Tensor:
        """Attend from ``query`` ``[B, Q, C]`` at ``reference_points`` ``[B, Q, 2]`` (x, y in
        [0, 1] of the BEV extent) to ``bev`` ``[B, H*W, C]``; returns ``[B, Q, C]``."""
        batch, num_query, _ = query.shape
        bev_h, bev_w = bev_hw
        heads, points = self.num_heads, self.num_points
        head_dim = self.embed_dims // heads
        value = self.value_proj(bev).reshape(batch, bev_h, bev_w, heads, head_dim)
        value = value.permute(0, 3, 4, 1, 2).reshape(batch * heads, head_dim, bev_h, bev_w)
        offsets = self.sampling_offsets(query).reshape(batch, num_query, heads, points, 2)
        offsets = torch.stack((offsets[..., 0] / bev_w, offsets[..., 1] / bev_h), dim=-1)  # cells -> [0, 1]
        locations = reference_points.reshape(batch, num_query, 1, 1, 2) + offsets
        grid = (2.0 * locations - 1.0).permute(0, 2, 1, 3, 4)
        grid = grid.reshape(batch * heads, num_query, points, 2)
        sampled = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        weights = self.attention_weights(query).reshape(batch, num_query, heads, points).softmax(-1)
        weights = weights.permute(0, 2, 1, 3).reshape(batch * heads, 1, num_query, points)
        out = (sampled * weights).sum(-1).reshape(batch, heads * head_dim, num_query)
        return self.output_proj(out.transpose(1, 2))


class DetrDecoderLayer(nn.Module):
    """Post-norm decoder layer: self-attention → norm → deformable cross-attention → norm →
    FFN → norm (BEVFormer's ``DetrTransformerDecoderLayer`` operation order)."""

    def __init__(
        self, embed_dims: int, num_heads: int = 4, num_points: int = 4, ffn_dims: int = 128
    ) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(embed_dims, num_heads, batch_first=True)
        self.cross_attn = DeformableBEVAttention(embed_dims, num_heads, num_points)
        self.ffn = nn.Sequential(
            nn.Linear(embed_dims, ffn_dims), nn.ReLU(inplace=True), nn.Linear(ffn_dims, embed_dims)
        )
        self.norms = nn.ModuleList([nn.LayerNorm(embed_dims) for _ in range(3)])

    def forward(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        reference_points: torch.Tensor,
        bev: torch.Tensor,
        bev_hw: tuple[int, int],
    ) -> torch.Tensor:
        q = query + query_pos
        query = self.norms[0](query + self.self_attn(q, q, query, need_weights=False)[0])
        cross = self.cross_attn(query + query_pos, reference_points[..., :2], bev, bev_hw)
        query = self.norms[1](query + cross)
        return self.norms[2](query + self.ffn(query))


class DetectionDecoder(nn.Module):
    """Stack of :class:`DetrDecoderLayer` with iterative reference-point refinement.

    Args:
        num_layers: decoder layers.
        embed_dims: query channels.
        num_heads: attention heads.
        num_points: deformable sampling points per head.
        ffn_dims: FFN hidden width.
    """

    def __init__(
        self,
        num_layers: int = 2,
        embed_dims: int = 64,
        num_heads: int = 4,
        num_points: int = 4,
        ffn_dims: int = 128,
    ) -> None:
        super().__init__()
        self.num_layers = num_layers
        self.layers = nn.ModuleList(
            [DetrDecoderLayer(embed_dims, num_heads, num_points, ffn_dims) for _ in range(num_layers)]
        )

    def forward(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        reference_points: torch.Tensor,
        bev: torch.Tensor,
        bev_hw: tuple[int, int],
        reg_branches: nn.ModuleList | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run all layers.

        Args:
            query: ``[B, Q, C]`` initial object query content.
            query_pos: ``[B, Q, C]`` object query positional part.
            reference_points: ``[B, Q, 3]`` initial (x, y, z) in [0, 1] of the range.
            bev: ``[B, H*W, C]``.
            bev_hw: ``(bev_h, bev_w)``.
            reg_branches: per-layer regression branches for box refinement, or ``None``.

        Returns:
            ``hs`` ``[L, B, Q, C]`` (each layer's output) and ``references`` ``[L, B, Q, 3]``
            (the reference points each layer *received*, in [0, 1]).
        """
        states, references = [], []
        for index, layer in enumerate(self.layers):
            references.append(reference_points)
            query = layer(query, query_pos, reference_points, bev, bev_hw)
            states.append(query)
            if reg_branches is not None:
                delta = reg_branches[index](query)
                logits = inverse_sigmoid(reference_points)
                xy = delta[..., 0:2] + logits[..., 0:2]
                z = delta[..., 4:5] + logits[..., 2:3]
                reference_points = torch.cat([xy, z], dim=-1).sigmoid().detach()
        return torch.stack(states), torch.stack(references)
