"""``caption_head`` of the reference stack, shaped like TOD3Cap's ``LLaMA_adapter``.

Per captioned object (one row of the caption batch, ``R = B * M`` rows):

1. BEV ``[B, C, H, W]`` → ``bev_proj`` (1x1 conv with stride ``bev_token_stride`` + GroupNorm +
   ReLU; TOD3Cap: ``downsample``, a stride-5 ``Conv3d`` + BN + ReLU giving 100 tokens from the
   50x50 BEV) → flattened BEV tokens → ``bev_token_proj`` Linear(C → qformer_dim) +
   ``bev_proj_norm`` LayerNorm (TOD3Cap: ``bev_proj`` + ``bev_proj_norm``).
2. The object's 10-value box code → ``box_proj`` Linear(10 → qformer_dim), one token
   (TOD3Cap: ``bbox_query``). Two options that TOD3Cap does not have, for the positive control of
   MTA (``experiment=positive_control``): ``object_token="box+bev"`` adds to that token the BEV
   feature bilinearly sampled at the box centre (``object_bev_proj``, Linear(C → qformer_dim)),
   so the object's own appearance reaches the Q-Former (the strided ``bev_proj`` keeps one BEV
   cell in ``bev_token_stride²``: most objects' cells never reach it); ``"box+lift"`` samples the
   detector's lift instead (its per-height image features before ``input_proj``, ``lift_channels``
   channels after the C BEV channels of the map the head gets), where an object's appearance is
   still linearly readable (the detector's BEV encoder, trained or not, leaves its paint colour at
   chance: ``benchmarks/colour_path_probe.py``); ``"box+image"`` samples the cameras instead: the
   backbone's first-stage features (stride 2, where the colour survives best) at the box centre's
   projection, averaged over the cameras that see it (the head then reads a :class:`CaptionMap`
   that carries those features and the cameras), ``"box+lift+image"`` both; ``num_facts > 0`` adds a
   learned embedding of a fact index given per object (``fact_embed``; index 0 = unknown), the
   oracle arm that hands the captioner a fact (the paint colour) directly.
3. ``visual_blocks``: ``qformer_depth`` pre-norm transformer blocks (timm ``Block`` layout,
   batch-first) over ``[box token; BEV tokens]``; each block returns ``[R, 1 + n_bev, D]`` and
   token 0 is the object token (the BLA tap).
4. The first ``num_visual_tokens`` tokens → ``visual_proj`` Linear(D → llm_dim) +
   ``visual_proj_norm`` LayerNorm → the visual prefix.
5. ``llm``: a PEFT LLaMA-Adapter wrapped Llama. TOD3Cap adds the visual tokens to its
   ``adapter_query`` and injects them with zero-init gates inside the last LLaMA layers; PEFT's
   adaption prompts are static (one learned prompt per layer, not conditioned on the input). Two
   ways in (``visual_injection``): ``"prefix"`` (default) feeds the visual tokens as
   ``inputs_embeds`` *before* the caption tokens, ``[visual prefix; <s>; caption; </s>]``;
   ``"adapter"`` injects them as TOD3Cap does, through zero-init gated attention in the last
   ``adapter_layers`` layers (:class:`~mta_plugin.reference.visual_adapter.VisualAdapter`, its gates
   trainable), and the LLM reads ``[<s>; caption; </s>]`` alone. A frozen pretrained LM hardly
   reads a prefix (measured: the adapter module's docstring). The LLM output object (``.logits``
   ``[R, P + S, V]``, ``P`` = :attr:`LLaMAAdapterCaptioner.prefix_len`) is what
   :meth:`LLaMAAdapterCaptioner.forward` returns.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from mta_plugin.boxes import BOX_CODE_SIZE
from mta_plugin.errors import MTAConfigError, ShapeError
from mta_plugin.reference.bev_encoder import project_to_cameras
from mta_plugin.reference.visual_adapter import VisualAdapter

OBJECT_TOKENS = ("box", "box+bev", "box+lift", "box+image", "box+lift+image")
LIFT_TOKENS = ("box+lift", "box+lift+image")
"""Object tokens that read the lift's channels after the BEV's in the caption map."""
IMAGE_TOKENS = ("box+image", "box+lift+image")
"""Object tokens that read the cameras (the caption map is a :class:`CaptionMap`)."""


class CaptionMap(NamedTuple):
    """What the caption head reads with ``object_token="box+image"``: the BEV map and the cameras.

    ``bev`` ``[B, C, H, W]``; ``image_features`` ``[B, N, C_img, h, w]`` (the backbone's first stage);
    ``intrinsics`` ``[B, N, 3, 3]`` and ``cam2ego`` ``[B, N, 4, 4]`` of the ``image_hw`` images.
    """

    bev: torch.Tensor
    image_features: torch.Tensor
    intrinsics: torch.Tensor
    cam2ego: torch.Tensor
    image_hw: tuple[int, int]

    @property
    def device(self) -> torch.device:
        return self.bev.device

    @property
    def dtype(self) -> torch.dtype:
        return self.bev.dtype
VISUAL_INJECTIONS = ("prefix", "adapter")


class RelationBlock(nn.Module):
    """Pre-norm transformer block: ``x + MHSA(LN(x))`` then ``x + MLP(LN(x))``.

    Args:
        dim: token width.
        num_heads: attention heads.
        mlp_ratio: MLP hidden width / ``dim``.

    Example:
        >>> RelationBlock(32, 4)(torch.rand(3, 5, 32)).shape
        torch.Size([3, 5, 32])
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, bias=True, batch_first=True)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class LLaMAAdapterCaptioner(nn.Module):
    """BEV + box → visual prefix → LLaMA-Adapter LLM (see the module docstring).

    Args:
        llm: the PEFT-wrapped causal LM (:func:`mta_plugin.reference.llm.apply_llama_adapter`).
        bev_dims: BEV channels (the detector's ``embed_dims``).
        bev_h: BEV rows.
        bev_w: BEV columns.
        qformer_dim: width of the relation Q-Former (paper 768).
        qformer_heads: its heads (paper 16).
        qformer_depth: its blocks (paper 8).
        bev_token_stride: stride of ``bev_proj`` (paper 5: 50x50 → 100 tokens).
        num_visual_tokens: Q-Former tokens handed to the LLM (paper 10).
        mlp_ratio: Q-Former MLP ratio.
        object_token: ``"box"`` (TOD3Cap), ``"box+bev"`` (plus the BEV feature at the box centre), ``"box+lift"``
            (plus the lift's features at the box centre), ``"box+image"`` (plus the cameras' first-stage
            features at the box centre's projection; the head then reads a :class:`CaptionMap`) or
            ``"box+lift+image"`` (both).
        lift_channels: channels of the lift after the BEV's in the map given to the head (``"box+lift"``).
        image_channels: channels of :attr:`CaptionMap.image_features` (``"box+image"``).
        object_image_gradient: with ``"box+image"``, whether the caption head's losses reach the backbone through
            the sampled image features (False: they are read detached, as fixed features).
        point_cloud_range: the BEV grid's ``(x_min, y_min, z_min, x_max, y_max, z_max)``, for ``"box+bev"``.
        num_facts: size of the oracle fact vocabulary (0: no fact embedding).
        visual_injection: ``"prefix"`` (visual tokens before the caption) or ``"adapter"`` (TOD3Cap's zero-init
            gated attention in the LLM's last ``adapter_layers`` layers).
        adapter_layers: the layers ``"adapter"`` injects into.
    """

    def __init__(
        self,
        llm: nn.Module,
        bev_dims: int = 64,
        bev_h: int = 20,
        bev_w: int = 20,
        qformer_dim: int = 128,
        qformer_heads: int = 4,
        qformer_depth: int = 8,
        bev_token_stride: int = 4,
        num_visual_tokens: int = 4,
        mlp_ratio: float = 4.0,
        object_token: str = "box",
        point_cloud_range: tuple[float, ...] | list[float] | None = None,
        num_facts: int = 0,
        visual_injection: str = "prefix",
        adapter_layers: int = 1,
        lift_channels: int = 0,
        image_channels: int = 0,
        object_image_gradient: bool = True,
    ) -> None:
        super().__init__()
        if visual_injection not in VISUAL_INJECTIONS:
            raise MTAConfigError(
                f"Expected `visual_injection` to be one of {VISUAL_INJECTIONS}, got {visual_injection!r}"
            )
        if object_token not in OBJECT_TOKENS:
            raise MTAConfigError(f"Expected `object_token` to be one of {OBJECT_TOKENS}, got {object_token!r}")
        if object_token != "box" and (point_cloud_range is None or len(point_cloud_range) != 6):
            raise MTAConfigError(
                f"Expected `point_cloud_range` (6 numbers) with `object_token={object_token!r}`, got "
                f"{point_cloud_range!r}"
            )
        if object_token in LIFT_TOKENS and (isinstance(lift_channels, bool) or not isinstance(lift_channels, int)
                                           or lift_channels < 1):
            raise MTAConfigError(
                f"Expected `lift_channels` >= 1 with `object_token={object_token!r}`, got {lift_channels!r}"
            )
        if object_token in IMAGE_TOKENS and (isinstance(image_channels, bool) or not isinstance(image_channels, int)
                                             or image_channels < 1):
            raise MTAConfigError(
                f"Expected `image_channels` >= 1 with `object_token={object_token!r}`, got {image_channels!r}"
            )
        if isinstance(num_facts, bool) or not isinstance(num_facts, int) or num_facts < 0:
            raise MTAConfigError(f"Expected `num_facts` to be an int >= 0, got {num_facts!r}")
        if bev_token_stride < 1 or qformer_depth < 1 or qformer_dim % qformer_heads:
            raise MTAConfigError(
                "Expected positive `bev_token_stride` and `qformer_depth` and `qformer_dim` "
                f"divisible by `qformer_heads`, got {bev_token_stride}, {qformer_depth}, "
                f"{qformer_dim}, {qformer_heads}"
            )
        self.num_bev_tokens = (-(-bev_h // bev_token_stride)) * (-(-bev_w // bev_token_stride))
        if not 1 <= num_visual_tokens <= 1 + self.num_bev_tokens:
            raise MTAConfigError(
                f"Expected `num_visual_tokens` to be in [1, {1 + self.num_bev_tokens}] "
                f"(box token + BEV tokens), got {num_visual_tokens}"
            )
        self.num_visual_tokens = num_visual_tokens
        self.llm_dim = llm.config.hidden_size
        self.bev_proj = nn.Sequential(
            nn.Conv2d(bev_dims, bev_dims, 1, stride=bev_token_stride, bias=False),
            nn.GroupNorm(min(8, bev_dims), bev_dims),
            nn.ReLU(inplace=True),
        )
        self.bev_token_proj = nn.Linear(bev_dims, qformer_dim)
        self.bev_proj_norm = nn.LayerNorm(qformer_dim)
        self.box_proj = nn.Linear(BOX_CODE_SIZE, qformer_dim)
        self.visual_blocks = nn.ModuleList(
            [RelationBlock(qformer_dim, qformer_heads, mlp_ratio) for _ in range(qformer_depth)]
        )
        self.visual_proj = nn.Linear(qformer_dim, self.llm_dim)
        self.visual_proj_norm = nn.LayerNorm(self.llm_dim)
        self.llm = llm
        # built after everything else, so that the default stack's initialisation draws are unchanged
        self.object_token = object_token
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range) if point_cloud_range else None
        self.bev_dims = bev_dims
        object_channels = {"box+bev": bev_dims, "box+lift": lift_channels, "box+lift+image": lift_channels}.get(
            object_token)
        self.object_bev_proj = nn.Linear(object_channels, qformer_dim) if object_channels else None
        self.fact_embed = nn.Embedding(1 + num_facts, qformer_dim) if num_facts else None
        self.object_image_gradient = bool(object_image_gradient)
        self.object_image_proj = nn.Linear(image_channels, qformer_dim) if object_token in IMAGE_TOKENS else None
        self.visual_injection = visual_injection
        self.visual_adapter = VisualAdapter(llm, adapter_layers) if visual_injection == "adapter" else None

    @property
    def prefix_len(self) -> int:
        """Positions before ``<s>`` in the LLM's input and logits: the visual prefix, 0 with ``"adapter"``."""
        return self.num_visual_tokens if self.visual_adapter is None else 0

    def _llm(self, prefix: torch.Tensor, embeds: torch.Tensor, mask: torch.Tensor, call: Any) -> Any:
        """Run ``call(inputs_embeds, attention_mask)`` with the visual tokens before the text or injected."""
        if self.visual_adapter is None:
            embeds = torch.cat([prefix.to(embeds.dtype), embeds], dim=1)
            mask = torch.cat([mask.new_ones(prefix.shape[:2]), mask], dim=1)
            return call(embeds, mask)
        with self.visual_adapter.injecting(prefix):
            return call(embeds, mask)

    def object_tokens(
        self, bev: torch.Tensor | CaptionMap, box_codes: torch.Tensor, sample_index: torch.Tensor,
        facts: torch.Tensor | None,
    ) -> torch.Tensor:
        """Token 0 of each row ``[R, qformer_dim]``: the box code's projection (+ what the object looks like at its
        centre, + its fact)."""
        views = bev if isinstance(bev, CaptionMap) else None
        if views is not None:
            bev = views.bev
        token = self.box_proj(box_codes)
        if self.object_image_proj is not None:
            if views is None:
                raise ShapeError(f"Expected a `CaptionMap` (BEV and cameras) with "
                                 f"`object_token={self.object_token!r}`, got a tensor")
            seen = self.image_at_centres(views, box_codes, sample_index)
            token = token + self.object_image_proj(seen if self.object_image_gradient else seen.detach())
        if self.object_bev_proj is not None:
            source = bev[:, self.bev_dims:] if self.object_token in LIFT_TOKENS else bev[:, : self.bev_dims]
            token = token + self.object_bev_proj(self.bev_at_centres(source, box_codes, sample_index))
        if self.fact_embed is not None:
            if facts is None:
                facts = torch.zeros(box_codes.shape[0], dtype=torch.long, device=box_codes.device)
            token = token + self.fact_embed(facts)
        return token

    @staticmethod
    def image_at_centres(views: CaptionMap, box_codes: torch.Tensor, sample_index: torch.Tensor) -> torch.Tensor:
        """The image features ``[R, C_img]`` at each row's box centre ``(x, y, z)``: bilinearly sampled at its
        projection in every camera of the row's sample that sees it, averaged over those (0 where none does; the
        location carries no gradient)."""
        feats = views.image_features
        batch, cams, channels, feat_h, feat_w = feats.shape
        rows = box_codes.shape[0]
        centres = box_codes[:, [0, 1, 4]].detach()  # box code: x, y, log w, log l, z, ...
        grid, valid = project_to_cameras(centres, views.intrinsics, views.cam2ego, views.image_hw)  # [B, N, R, ·]
        sampled = F.grid_sample(feats.reshape(batch * cams, channels, feat_h, feat_w),
                                grid.reshape(batch * cams, rows, 1, 2).to(feats.dtype), mode="bilinear",
                                padding_mode="zeros", align_corners=False).view(batch, cams, channels, rows)
        index = torch.arange(rows, device=box_codes.device)
        per_row = sampled[sample_index, :, :, index]  # [R, N, C_img]: each row in its own sample's cameras
        weight = valid[sample_index, :, index].to(per_row.dtype)  # [R, N]
        return (per_row * weight[..., None]).sum(dim=1) / weight.sum(dim=1, keepdim=True).clamp_min(1.0)

    def bev_at_centres(self, bev: torch.Tensor, box_codes: torch.Tensor, sample_index: torch.Tensor) -> torch.Tensor:
        """The BEV feature ``[R, C]`` bilinearly sampled at each row's box centre (the location carries no gradient).

        BEV column ``j`` runs along ego +x and row ``i`` along +y over ``point_cloud_range`` (cell centres at
        ``x_min + (j + 0.5) · cell``), which is ``grid_sample``'s ``align_corners=False`` convention.
        """
        assert self.point_cloud_range is not None
        x0, y0, _, x1, y1, _ = self.point_cloud_range
        centre = box_codes[:, :2].detach()
        grid = torch.stack([(centre[:, 0] - x0) / (x1 - x0), (centre[:, 1] - y0) / (y1 - y0)], dim=-1) * 2.0 - 1.0
        sampled = F.grid_sample(bev[sample_index], grid.view(-1, 1, 1, 2).to(bev.dtype), mode="bilinear",
                                padding_mode="zeros", align_corners=False)
        return sampled.view(sampled.shape[0], -1)

    def encode_visual(
        self, bev: torch.Tensor | CaptionMap, box_codes: torch.Tensor, sample_index: torch.Tensor,
        facts: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Visual prefix ``[R, num_visual_tokens, llm_dim]`` for ``R`` objects.

        Args:
            bev: ``[B, C, H, W]``, or a :class:`CaptionMap` (``object_token="box+image"``).
            box_codes: ``[R, 10]`` box code of each object.
            sample_index: ``[R]`` int64, the batch sample each object belongs to.
            facts: ``[R]`` int64 oracle fact of each object (``num_facts > 0`` only; None: unknown, 0).
        """
        if box_codes.dim() != 2 or box_codes.shape[-1] != BOX_CODE_SIZE:
            raise ShapeError(f"Expected `box_codes` to be [R, 10], got {tuple(box_codes.shape)}")
        bev_map = bev.bev if isinstance(bev, CaptionMap) else bev
        tokens = self.bev_proj(bev_map[:, : self.bev_dims]).flatten(2).transpose(1, 2)
        tokens = self.bev_proj_norm(self.bev_token_proj(tokens))[sample_index]
        x = torch.cat([self.object_tokens(bev, box_codes, sample_index, facts).unsqueeze(1), tokens], dim=1)
        for block in self.visual_blocks:
            x = block(x)
        return self.visual_proj_norm(self.visual_proj(x[:, : self.num_visual_tokens]))

    def forward(
        self,
        bev: torch.Tensor | CaptionMap,
        box_codes: torch.Tensor,
        sample_index: torch.Tensor,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor,
        facts: torch.Tensor | None = None,
    ):
        """Teacher-forced LLM pass over ``[visual prefix; input_ids]``.

        Args:
            bev: ``[B, C, H, W]``.
            box_codes: ``[R, 10]``.
            sample_index: ``[R]``.
            input_ids: ``[R, S]`` text tokens (``<s> caption </s> <pad>...``).
            attention_mask: ``[R, S]`` 1 for real tokens, 0 for padding.
            facts: ``[R]`` oracle facts (see :meth:`encode_visual`).

        Returns:
            The LLM output (``CausalLMOutputWithPast``) with ``.logits`` ``[R, P + S, V]``,
            ``P = num_visual_tokens``; logits at position ``t`` predict the token at ``t + 1``.
        """
        prefix = self.encode_visual(bev, box_codes, sample_index, facts)
        text = self.llm.get_input_embeddings()(input_ids)
        return self._llm(prefix, text, attention_mask, lambda e, m: self.llm(inputs_embeds=e, attention_mask=m))

    @torch.no_grad()
    def generate(
        self,
        bev: torch.Tensor | CaptionMap,
        box_codes: torch.Tensor,
        sample_index: torch.Tensor,
        bos_token_id: int,
        eos_token_id: int,
        pad_token_id: int,
        max_new_tokens: int = 32,
        top_p: float | None = None,
        temperature: float = 1.0,
        facts: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Generate captions after ``[visual prefix; <s>]``: greedy, or nucleus (top-p)
        sampling when ``top_p`` is given (``facts``: see :meth:`encode_visual`).

        Returns:
            ``[R, <= max_new_tokens]`` generated token ids (``pad_token_id`` after eos).
        """
        from transformers import GenerationConfig

        prefix = self.encode_visual(bev, box_codes, sample_index, facts)
        bos = torch.full((prefix.shape[0], 1), bos_token_id, dtype=torch.long, device=prefix.device)
        text = self.llm.get_input_embeddings()(bos).to(prefix.dtype)
        sample = top_p is not None
        config = GenerationConfig(
            max_new_tokens=max_new_tokens,
            do_sample=sample,
            top_p=top_p if sample else None,
            top_k=None,
            temperature=temperature if sample else None,
            eos_token_id=eos_token_id,
            pad_token_id=pad_token_id,
            bos_token_id=bos_token_id,
        )
        mask = torch.ones(text.shape[:2], dtype=torch.long, device=text.device)
        return self._llm(prefix, text, mask, lambda e, m: self.llm.generate(inputs_embeds=e, attention_mask=m,
                                                                             generation_config=config))
