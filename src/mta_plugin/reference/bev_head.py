"""``pts_bbox_head`` of the reference stack: a compact, BEVFormer-shaped detection head.

Module paths mirror BEVFormer's ``BEVFormerHead`` (``bev_embedding``, ``query_embedding``,
``positional_encoding``, ``transformer.encoder``, ``transformer.decoder.layers.<i>``,
``transformer.reference_points``, ``cls_branches.<i>``, ``reg_branches.<i>``) and so does the
output dict of :meth:`BEVFormerLiteHead.forward`:

* ``bev_embed`` ``(bev_h * bev_w, B, C)``,
* ``all_cls_scores`` ``(num_layers, B, num_queries, num_classes)`` logits,
* ``all_bbox_preds`` ``(num_layers, B, num_queries, 10)`` box codes
  ``(cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy)``,
* ``enc_cls_scores`` / ``enc_bbox_preds`` ``None`` (no two-stage), as in BEVFormer.

Box centres are **metric** ego-frame metres, exactly like BEVFormer (its head denormalises the
sigmoid reference into ``point_cloud_range``) and like :func:`mta_plugin.boxes.encode_boxes`, so
``decode_boxes(all_bbox_preds[-1])`` gives decoded boxes directly. The BEV encoder is the
geometric lift of :mod:`mta_plugin.reference.bev_encoder`, not spatial cross-attention.

**Grid-initialised reference points** (``reference_init="grid"``, the default; BEVFormer's own
initialisation is ``"random"``): the initial reference point of query ``q`` is
``sigmoid(transformer.reference_points(query_pos_q))`` in both cases, but with ``"grid"`` the
``reference_points`` Linear starts as the identity on the first three channels of ``query_pos``
(zero elsewhere, zero bias) and those channels start at the logits of a regular
:func:`grid_reference_points` grid over the BEV (and of :data:`REFERENCE_Z`). Every query then
starts in its own BEV cell, so the Hungarian matcher assigns each object to a nearby query from
the first step and the decoder refines local offsets instead of first spreading random points
over the range, which makes a DETR head converge in a few hundred steps. Both stay learnable;
module names, parameter shapes and the output dict are the same for both initialisations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from mta_plugin.boxes import BOX_CODE_SIZE, encode_boxes
from mta_plugin.errors import MTAConfigError
from mta_plugin.reference.bev_encoder import LiftBEVEncoder
from mta_plugin.reference.decoder import DetectionDecoder, inverse_sigmoid
from mta_plugin.reference.losses import sigmoid_focal_loss, weighted_l1_loss
from mta_plugin.reference.matching import Assignment, assign_queries

DEFAULT_POINT_CLOUD_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
"""BEVFormer's nuScenes range ``(x_min, y_min, z_min, x_max, y_max, z_max)``."""

REFERENCE_INITS = ("grid", "random")
"""Initialisations of the object queries' reference points (see the module docstring)."""

REFERENCE_Z = 0.75
"""Initial normalised height of grid reference points: ``z_min + 0.75 * (z_max - z_min)``
(1.0 m in BEVFormer's range, about the centre height of a car standing on the ground)."""


def grid_reference_points(num_queries: int) -> torch.Tensor:
    """A near-square grid of ``num_queries`` BEV points ``(x, y)`` in (0, 1), at cell centres.

    ``rows = floor(sqrt(Q))`` rows along y and ``cols = ceil(Q / rows)`` columns along x; point
    ``q`` is row ``q // cols``, column ``q % cols`` (the last row may be incomplete).

    Example:
        >>> grid_reference_points(4)
        tensor([[0.2500, 0.2500],
                [0.7500, 0.2500],
                [0.2500, 0.7500],
                [0.7500, 0.7500]])
    """
    if int(num_queries) < 1:
        raise MTAConfigError(f"Expected `num_queries` to be a positive int, got {num_queries}")
    rows = max(1, math.isqrt(int(num_queries)))
    cols = math.ceil(num_queries / rows)
    index = torch.arange(num_queries)
    x = (index % cols + 0.5) / cols
    y = (index // cols + 0.5) / rows
    return torch.stack([x, y], dim=-1)


DEFAULT_CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
"""BEVFormer's per-dimension L1 weights (velocity down-weighted)."""


class LearnedPositionalEncoding(nn.Module):
    """mmdet's ``LearnedPositionalEncoding``: ``[col_embed(x), row_embed(y)]`` per BEV cell."""

    def __init__(self, num_feats: int, row_num_embed: int, col_num_embed: int) -> None:
        super().__init__()
        self.row_embed = nn.Embedding(row_num_embed, num_feats)
        self.col_embed = nn.Embedding(col_num_embed, num_feats)

    def forward(self, batch_size: int) -> torch.Tensor:
        """Return ``[batch_size, 2 * num_feats, rows, cols]``."""
        rows, cols = self.row_embed.num_embeddings, self.col_embed.num_embeddings
        x_embed = self.col_embed.weight.unsqueeze(0).expand(rows, -1, -1)
        y_embed = self.row_embed.weight.unsqueeze(1).expand(-1, cols, -1)
        pos = torch.cat([x_embed, y_embed], dim=-1).permute(2, 0, 1)
        return pos.unsqueeze(0).expand(batch_size, -1, -1, -1)


class PerceptionTransformerLite(nn.Module):
    """BEV encoder + object decoder (BEVFormer's ``PerceptionTransformer`` without temporal
    fusion or CAN-bus input).

    With ``bev_query_content`` the object queries' content is initialised with the BEV feature
    at their initial reference point (bilinear, added to the learned ``query``), like the
    encoder-initialised queries of two-stage Deformable DETR; BEVFormer does not do this.
    """

    def __init__(
        self,
        encoder: LiftBEVEncoder,
        decoder: DetectionDecoder,
        embed_dims: int,
        bev_query_content: bool = False,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder
        self.reference_points = nn.Linear(embed_dims, 3)
        self.bev_query_content = bool(bev_query_content)

    def forward(
        self,
        img_feats: torch.Tensor,
        intrinsics: torch.Tensor,
        cam2ego: torch.Tensor,
        image_hw: tuple[int, int],
        bev_queries: torch.Tensor,
        object_query_embeds: torch.Tensor,
        bev_pos: torch.Tensor,
        reg_branches: nn.ModuleList | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return ``bev_embed`` ``(H*W, B, C)``, ``hs`` ``(L, B, Q, C)`` and the per-layer
        input reference points ``(L, B, Q, 3)``."""
        batch = img_feats.shape[0]
        bev = self.encoder(img_feats, intrinsics, cam2ego, image_hw, bev_queries, bev_pos)
        embed_dims = bev.shape[-1]
        query_pos, query = torch.split(object_query_embeds, embed_dims, dim=1)
        query_pos = query_pos.unsqueeze(0).expand(batch, -1, -1)
        query = query.unsqueeze(0).expand(batch, -1, -1)
        reference_points = self.reference_points(query_pos).sigmoid()
        bev_hw = (self.encoder.bev_h, self.encoder.bev_w)
        if self.bev_query_content:
            query = query + sample_bev(bev, bev_hw, reference_points[..., :2])
        hs, references = self.decoder(query, query_pos, reference_points, bev, bev_hw, reg_branches)
        return bev.transpose(0, 1), hs, references


def sample_bev(bev: torch.Tensor, bev_hw: tuple[int, int], points: torch.Tensor) -> torch.Tensor:
    """Bilinear BEV features ``[B, Q, C]`` at ``points`` ``[B, Q, 2]`` ((x, y) in [0, 1] of the
    BEV extent; cell ``(i, j)``'s centre is at ``((j + 0.5) / bev_w, (i + 0.5) / bev_h)``) from
    ``bev`` ``[B, bev_h * bev_w, C]`` (zeros outside)."""
    batch, _, channels = bev.shape
    bev_map = bev.transpose(1, 2).reshape(batch, channels, *bev_hw)
    grid = (2.0 * points - 1.0).unsqueeze(2)  # [B, Q, 1, 2]
    sampled = F.grid_sample(bev_map, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return sampled.squeeze(-1).transpose(1, 2)


def _cls_branch(embed_dims: int, num_classes: int, num_fcs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(num_fcs):
        layers += [nn.Linear(embed_dims, embed_dims), nn.LayerNorm(embed_dims), nn.ReLU(inplace=True)]
    last = nn.Linear(embed_dims, num_classes)
    nn.init.constant_(last.bias, -math.log((1 - 0.01) / 0.01))  # prior probability 0.01
    return nn.Sequential(*layers, last)


def _reg_branch(embed_dims: int, num_fcs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(num_fcs):
        layers += [nn.Linear(embed_dims, embed_dims), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(embed_dims, BOX_CODE_SIZE))


class BEVFormerLiteHead(nn.Module):
    """BEVFormer-shaped BEV detection head (see the module docstring for the output contract).

    Args:
        num_classes: detection classes (nuScenes: 10).
        embed_dims: channels of image features, BEV and queries.
        num_queries: object queries.
        num_layers: decoder layers (each with its own cls and reg branch).
        bev_h: BEV rows (along y).
        bev_w: BEV columns (along x).
        point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` metres.
        num_points_in_pillar: heights sampled per BEV cell by the lift.
        num_encoder_layers: residual conv blocks after the lift.
        num_heads: decoder attention heads.
        num_points: deformable sampling points per head.
        ffn_dims: decoder FFN width.
        num_reg_fcs: hidden layers of the cls / reg branches.
        code_weights: per-dimension L1 weights of the box loss.
        loss_cls_weight: weight of ``loss_cls`` in ``loss_det`` (BEVFormer: 2.0).
        loss_bbox_weight: weight of ``loss_bbox`` in ``loss_det`` (BEVFormer: 0.25).
        match_cls_weight: focal cost weight of the assigner (BEVFormer: 2.0).
        match_reg_weight: L1 cost weight of the assigner (BEVFormer: 0.25).
        reference_init: ``"grid"`` (default) or ``"random"`` (BEVFormer's); module docstring.
        bev_query_content: initialise the query content from the BEV at the reference points
            (:class:`PerceptionTransformerLite`; BEVFormer: no).
        loss_heatmap_weight: weight of the auxiliary BEV centre-heatmap loss in ``loss_det``
            (:meth:`heatmap_loss`; 0 turns it off; BEVFormer has none).
    """

    def __init__(
        self,
        num_classes: int = 10,
        embed_dims: int = 64,
        num_queries: int = 100,
        num_layers: int = 2,
        bev_h: int = 20,
        bev_w: int = 20,
        point_cloud_range: Sequence[float] = DEFAULT_POINT_CLOUD_RANGE,
        num_points_in_pillar: int = 4,
        num_encoder_layers: int = 2,
        num_heads: int = 4,
        num_points: int = 4,
        ffn_dims: int = 128,
        num_reg_fcs: int = 2,
        code_weights: Sequence[float] = DEFAULT_CODE_WEIGHTS,
        loss_cls_weight: float = 2.0,
        loss_bbox_weight: float = 0.25,
        match_cls_weight: float = 2.0,
        match_reg_weight: float = 0.25,
        reference_init: str = "grid",
        bev_query_content: bool = True,
        loss_heatmap_weight: float = 1.0,
    ) -> None:
        super().__init__()
        if reference_init not in REFERENCE_INITS:
            raise MTAConfigError(
                f"Expected `reference_init` to be one of {REFERENCE_INITS}, got {reference_init!r}"
            )
        _check_head_args(embed_dims, num_queries, num_layers, bev_h, bev_w, point_cloud_range)
        if len(code_weights) != BOX_CODE_SIZE:
            raise MTAConfigError(
                f"Expected `code_weights` to have {BOX_CODE_SIZE} values, got {len(code_weights)}"
            )
        self.num_classes = num_classes
        self.embed_dims = embed_dims
        self.num_queries = num_queries
        self.bev_h, self.bev_w = bev_h, bev_w
        self.pc_range = tuple(float(v) for v in point_cloud_range)
        self.loss_cls_weight, self.loss_bbox_weight = loss_cls_weight, loss_bbox_weight
        self.match_cls_weight, self.match_reg_weight = match_cls_weight, match_reg_weight
        self.register_buffer("code_weights", torch.tensor(code_weights, dtype=torch.float32))
        self.bev_embedding = nn.Embedding(bev_h * bev_w, embed_dims)
        self.query_embedding = nn.Embedding(num_queries, embed_dims * 2)
        self.positional_encoding = LearnedPositionalEncoding(embed_dims // 2, bev_h, bev_w)
        encoder = LiftBEVEncoder(
            embed_dims, bev_h, bev_w, self.pc_range, num_points_in_pillar, num_encoder_layers
        )
        decoder = DetectionDecoder(num_layers, embed_dims, num_heads, num_points, ffn_dims)
        self.transformer = PerceptionTransformerLite(encoder, decoder, embed_dims, bev_query_content)
        self.cls_branches = nn.ModuleList(
            [_cls_branch(embed_dims, num_classes, num_reg_fcs) for _ in range(num_layers)]
        )
        self.reg_branches = nn.ModuleList([_reg_branch(embed_dims, num_reg_fcs) for _ in range(num_layers)])
        # Auxiliary dense head (training only): per-class centre heatmap logits of the BEV.
        self.loss_heatmap_weight = float(loss_heatmap_weight)
        self.heatmap_branch = nn.Conv2d(embed_dims, num_classes, 1)
        nn.init.normal_(self.heatmap_branch.weight, std=0.01)
        nn.init.constant_(self.heatmap_branch.bias, -math.log((1 - 0.01) / 0.01))
        self.reference_init = reference_init
        if reference_init == "grid":
            self._init_grid_references()

    @torch.no_grad()
    def _init_grid_references(self) -> None:
        """Start every query's reference point on :func:`grid_reference_points` (module docstring)."""
        dims = self.embed_dims
        if dims < 3:
            raise MTAConfigError(f"Expected `embed_dims` >= 3 for reference_init='grid', got {dims}")
        linear = self.transformer.reference_points
        linear.weight.zero_()
        linear.weight[:, :3] = torch.eye(3)
        linear.bias.zero_()
        grid = grid_reference_points(self.num_queries)
        z = torch.full((self.num_queries, 1), REFERENCE_Z)
        # query_embedding = [query_pos | query]: the first three channels of query_pos.
        self.query_embedding.weight[:, :3] = inverse_sigmoid(torch.cat([grid, z], dim=-1))

    def initial_reference_points(self) -> torch.Tensor:
        """The decoder's input reference points ``[num_queries, 3]`` (x, y, z in [0, 1])."""
        query_pos = self.query_embedding.weight[:, : self.embed_dims]
        return self.transformer.reference_points(query_pos).sigmoid()

    def forward(
        self,
        img_feats: torch.Tensor,
        intrinsics: torch.Tensor,
        cam2ego: torch.Tensor,
        image_hw: tuple[int, int],
    ) -> dict[str, torch.Tensor | None]:
        """Detect objects.

        Args:
            img_feats: ``[B, N, C, h, w]`` camera features (BEVFormer's ``mlvl_feats[0]``).
            intrinsics: ``[B, N, 3, 3]``.
            cam2ego: ``[B, N, 4, 4]``.
            image_hw: ``(H, W)`` of the input images.

        Returns:
            BEVFormer's output dict (module docstring).
        """
        bev_pos = self.positional_encoding(img_feats.shape[0])
        bev_embed, hs, references = self.transformer(
            img_feats, intrinsics, cam2ego, image_hw, self.bev_embedding.weight,
            self.query_embedding.weight, bev_pos, self.reg_branches,
        )
        all_cls, all_bbox = [], []
        for lvl in range(hs.shape[0]):
            all_cls.append(self.cls_branches[lvl](hs[lvl]))
            all_bbox.append(self._decode_layer(self.reg_branches[lvl](hs[lvl]), references[lvl]))
        return {
            "bev_embed": bev_embed,
            "all_cls_scores": torch.stack(all_cls),
            "all_bbox_preds": torch.stack(all_bbox),
            "enc_cls_scores": None,
            "enc_bbox_preds": None,
        }

    def _decode_layer(self, delta: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """Add the regression deltas to the reference (logit space) and denormalise the centre."""
        ref = inverse_sigmoid(reference)
        x0, y0, z0, x1, y1, z1 = self.pc_range
        low = delta.new_tensor([x0, y0])
        span = delta.new_tensor([x1 - x0, y1 - y0])
        cxy = (delta[..., 0:2] + ref[..., 0:2]).sigmoid() * span + low
        cz = (delta[..., 4:5] + ref[..., 2:3]).sigmoid() * (z1 - z0) + z0
        return torch.cat([cxy, delta[..., 2:4], cz, delta[..., 5:]], dim=-1)

    def loss(
        self,
        gt_boxes: Sequence[torch.Tensor],
        gt_labels: Sequence[torch.Tensor],
        preds: dict[str, torch.Tensor | None],
    ) -> tuple[dict[str, torch.Tensor], list[Assignment]]:
        """BEVFormer's detection loss, summed over decoder layers (aux losses).

        Each layer is matched to the ground truth on its own (Hungarian, see
        :mod:`~mta_plugin.reference.matching`); its focal loss (all queries, background = all
        zero targets) and L1 box loss (matched queries, ``code_weights``) are divided by the
        batch's number of matched queries (at least 1).

        Args:
            gt_boxes: per sample ``[n_i, 9]`` decoded ego-frame boxes.
            gt_labels: per sample ``[n_i]`` int64 class indices.
            preds: the output of :meth:`forward`.

        Returns:
            ``({"loss_cls", "loss_bbox", "loss_heatmap", "loss_det"}, assignment)`` where
            ``loss_cls`` and ``loss_bbox`` are unweighted sums over layers, ``loss_heatmap`` is
            :meth:`heatmap_loss` (absent when ``loss_heatmap_weight`` is 0), ``loss_det =
            loss_cls_weight * loss_cls + loss_bbox_weight * loss_bbox + loss_heatmap_weight *
            loss_heatmap``, and ``assignment`` is the last layer's per-sample :class:`Assignment`.
        """
        all_cls, all_bbox = preds["all_cls_scores"], preds["all_bbox_preds"]
        gt_codes = [encode_boxes(b.to(all_bbox.dtype)) for b in gt_boxes]
        loss_cls = all_cls.new_zeros(())
        loss_bbox = all_cls.new_zeros(())
        assignment: list[Assignment] = []
        for lvl in range(all_cls.shape[0]):
            layer_cls, layer_bbox, assignment = self._layer_loss(
                all_cls[lvl], all_bbox[lvl], gt_codes, gt_labels
            )
            loss_cls = loss_cls + layer_cls
            loss_bbox = loss_bbox + layer_bbox
        loss_det = self.loss_cls_weight * loss_cls + self.loss_bbox_weight * loss_bbox
        losses = {"loss_cls": loss_cls, "loss_bbox": loss_bbox}
        if self.loss_heatmap_weight > 0:
            losses["loss_heatmap"] = self.heatmap_loss(gt_boxes, gt_labels, preds["bev_embed"])
            loss_det = loss_det + self.loss_heatmap_weight * losses["loss_heatmap"]
        losses["loss_det"] = loss_det
        return losses, assignment

    def heatmap_targets(
        self, gt_boxes: Sequence[torch.Tensor], gt_labels: Sequence[torch.Tensor]
    ) -> torch.Tensor:
        """CenterPoint-style targets ``[B, num_classes, bev_h, bev_w]``: per object, a Gaussian
        (sigma = 1 cell) around the cell holding its centre, 1 at that cell, max over objects;
        objects outside the BEV are skipped."""
        device = gt_boxes[0].device if len(gt_boxes) else torch.device("cpu")
        target = torch.zeros(len(gt_boxes), self.num_classes, self.bev_h, self.bev_w, device=device)
        x0, y0, _, x1, y1, _ = self.pc_range
        rows = torch.arange(self.bev_h, device=device, dtype=torch.float32).view(-1, 1)
        cols = torch.arange(self.bev_w, device=device, dtype=torch.float32).view(1, -1)
        for b, (boxes, labels) in enumerate(zip(gt_boxes, gt_labels)):
            boxes, labels = boxes.to(device=device, dtype=torch.float64), labels.to(device).long()
            j = torch.floor((boxes[:, 0] - x0) / (x1 - x0) * self.bev_w)
            i = torch.floor((boxes[:, 1] - y0) / (y1 - y0) * self.bev_h)
            keep = (i >= 0) & (i < self.bev_h) & (j >= 0) & (j < self.bev_w)
            keep &= (labels >= 0) & (labels < self.num_classes)
            i, j = i[keep].float().view(-1, 1, 1), j[keep].float().view(-1, 1, 1)
            gauss = torch.exp(-((rows - i) ** 2 + (cols - j) ** 2) / 2.0)  # [n, bev_h, bev_w]
            cells = gauss.reshape(len(gauss), self.bev_h * self.bev_w)
            index = labels[keep].view(-1, 1).expand_as(cells)
            target[b].view(self.num_classes, -1).scatter_reduce_(0, index, cells, "amax")  # max per class
        return target

    def heatmap_loss(
        self,
        gt_boxes: Sequence[torch.Tensor],
        gt_labels: Sequence[torch.Tensor],
        bev_embed: torch.Tensor,
    ) -> torch.Tensor:
        """Auxiliary CenterNet focal loss of ``heatmap_branch(bev)`` against
        :meth:`heatmap_targets`: ``-(1 - p)^2 log p`` at the centre cells and
        ``-(1 - t)^4 p^2 log(1 - p)`` elsewhere, summed and divided by the number of centres
        (at least 1). It supervises every BEV cell, so the lift and BEV convs learn where the
        objects are much sooner than through the sparse Hungarian-matched losses alone."""
        bev = bev_embed.permute(1, 2, 0).reshape(bev_embed.shape[1], -1, self.bev_h, self.bev_w)
        logits = self.heatmap_branch(bev)
        target = self.heatmap_targets(gt_boxes, gt_labels).to(logits.dtype)
        pos = target.eq(1.0)
        log_p = F.logsigmoid(logits)
        log_not_p = F.logsigmoid(-logits)
        prob = logits.sigmoid()
        pos_loss = -((1 - prob) ** 2 * log_p)[pos].sum()
        neg_loss = -(((1 - target) ** 4) * prob**2 * log_not_p)[~pos].sum()
        return (pos_loss + neg_loss) / max(int(pos.sum()), 1)

    def _layer_loss(
        self,
        cls_scores: torch.Tensor,
        bbox_preds: torch.Tensor,
        gt_codes: Sequence[torch.Tensor],
        gt_labels: Sequence[torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor, list[Assignment]]:
        assignment = [
            assign_queries(
                cls_scores[b], bbox_preds[b], gt_codes[b], gt_labels[b],
                self.match_cls_weight, self.match_reg_weight,
            )
            for b in range(cls_scores.shape[0])
        ]
        batch_index = torch.cat(
            [torch.full_like(a.query_index, b) for b, a in enumerate(assignment)]
        )
        query_index = torch.cat([a.query_index for a in assignment])
        labels = torch.cat([gt_labels[b][a.gt_index] for b, a in enumerate(assignment)])
        targets = torch.cat([gt_codes[b][a.gt_index] for b, a in enumerate(assignment)])
        num_pos = max(int(query_index.numel()), 1)
        cls_targets = torch.zeros_like(cls_scores)
        cls_targets[batch_index, query_index, labels] = 1.0
        loss_cls = sigmoid_focal_loss(cls_scores, cls_targets, avg_factor=num_pos)
        matched = bbox_preds[batch_index, query_index]
        loss_bbox = weighted_l1_loss(matched, targets, self.code_weights, avg_factor=num_pos)
        return loss_cls, loss_bbox, assignment


def _check_head_args(
    embed_dims: int,
    num_queries: int,
    num_layers: int,
    bev_h: int,
    bev_w: int,
    point_cloud_range: Sequence[float],
) -> None:
    for name, value in (
        ("num_queries", num_queries), ("num_layers", num_layers), ("bev_h", bev_h), ("bev_w", bev_w)
    ):
        if int(value) < 1:
            raise MTAConfigError(f"Expected `{name}` to be a positive int, got {value}")
    if embed_dims < 2 or embed_dims % 2:
        raise MTAConfigError(f"Expected `embed_dims` to be a positive even int, got {embed_dims}")
    pcr = tuple(point_cloud_range)
    if len(pcr) != 6 or not all(pcr[i] < pcr[i + 3] for i in range(3)):
        raise MTAConfigError(
            "Expected `point_cloud_range` to be (x_min, y_min, z_min, x_max, y_max, z_max) with "
            f"min < max, got {pcr}"
        )
