"""``TOD3CapLite``: the reference BEV detection + dense captioning stack (plain ``nn.Module``).

Module paths (the tap paths MTA hooks), as in TOD3Cap:

* ``img_backbone`` — :class:`~mta_plugin.reference.backbone.ImageBackbone`, shared by the cameras;
* ``pts_bbox_head`` — :class:`~mta_plugin.reference.bev_head.BEVFormerLiteHead`, returns
  BEVFormer's dict (``bev_embed``, ``all_cls_scores``, ``all_bbox_preds``, ...);
* ``caption_head`` — :class:`~mta_plugin.reference.caption_head.LLaMAAdapterCaptioner` with
  ``caption_head.visual_blocks.<i>`` (relation Q-Former blocks) and ``caption_head.llm``.

Training (:meth:`TOD3CapLite.forward_train`) runs the detector once and the caption head once,
so a forward hook on any of those paths fires exactly once per step. Per sample, up to
``captions_per_sample`` (M, TOD3Cap: 8) matched ground-truth objects with a caption are
captioned; when fewer are matched, matched ones are repeated (``valid=False``) and a sample with
none gets M padding rows (``valid=False``, empty caption, all-False ``caption_mask``), so the
caption batch always has ``B * M`` rows. The LM loss covers ``caption_mask & valid``.

Box token input while training (``box_input``): ``"pred"`` (default: the matched query's
last-layer box code, with gradient, so the LM loss also trains the detection head's box branch;
the paper's Eq. 1 takes d₀ from the detection head, and TOD3Cap's ``LLaMA_adapter`` is fed
``bbox_preds[pos_inds]``) or ``"gt"`` (teacher forcing with the matched GT's box code, no
gradient into the box branch; an ablation, not what either paper trains). At inference the
predicted box code is always used.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from mta_plugin.boxes import BOX_CODE_SIZE, DECODED_BOX_SIZE, encode_boxes
from mta_plugin.errors import DataFormatError, MTAConfigError, ShapeError
from mta_plugin.reference.caption_head import IMAGE_TOKENS, LIFT_TOKENS, CaptionMap
from mta_plugin.reference.matching import Assignment
from mta_plugin.reference.nms_free_coder import NMSFreeCoder

BOX_INPUTS = ("gt", "pred")
CAPTION_SAMPLING = ("random", "first")
IGNORE_INDEX = -100


@dataclass
class TrainOutput:
    """What :meth:`TOD3CapLite.forward_train` returns.

    Attributes:
        losses: ``loss_cls``, ``loss_bbox`` (sums over decoder layers), ``loss_heatmap`` (the
            auxiliary BEV heatmap loss), ``loss_det`` (``2.0 * loss_cls + 0.25 * loss_bbox +
            1.0 * loss_heatmap`` by default) and ``loss_lm``.
        caption_targets: per caption row (``R = B * M`` rows, in the order of the Q-Former and
            LLM batch): ``captions`` list[str]; ``query_index`` int64 ``[R, 2]`` (batch index,
            query index into ``all_cls_scores[-1]``); ``caption_mask`` bool ``[R, T]``, True at
            the logits positions that predict caption tokens (words and ``</s>``);
            ``valid`` bool ``[R]``; ``target_ids`` int64 ``[R, T]`` (the token each masked
            position predicts, ``-100`` elsewhere); ``gt_index`` int64 ``[R]`` (-1 for padding).
        det_outputs: the ``pts_bbox_head`` output dict of this step.
        llm_output: the caption head's LLM output (``.logits`` ``[R, T, V]``).
        assignment: the last decoder layer's per-sample Hungarian assignment.
    """

    losses: dict[str, torch.Tensor]
    caption_targets: dict[str, Any]
    det_outputs: dict[str, torch.Tensor | None]
    llm_output: Any
    assignment: list[Assignment]


@dataclass
class CaptionRows:
    """The objects captioned in one step, one entry per caption row."""

    sample_index: torch.Tensor
    query_index: torch.Tensor
    gt_index: torch.Tensor
    valid: torch.Tensor
    has_caption: torch.Tensor
    captions: list[str]


@dataclass
class GTBoxCaptions:
    """Captions of the ground-truth objects, captioned from their GT boxes (:meth:`TOD3CapLite.caption_gt_boxes`).

    One entry per captioned object: every GT object with a non-empty caption, at most ``max_objects`` per
    sample (the lowest GT indices), in batch order.

    Attributes:
        sample_index: int64 ``[R]``, the batch sample of each object.
        gt_index: int64 ``[R]``, its index among the sample's GT objects.
        captions: the ``R`` generated captions (empty when generation was not asked for).
        references: the ``R`` GT captions.
        nll: float64 ``[R]``, the summed teacher-forced cross-entropy of each GT caption's tokens (the
            tokens the LM loss supervises: the caption, truncated to ``max_caption_tokens``, and ``</s>``).
        num_tokens: int64 ``[R]``, how many tokens each ``nll`` sums over.
        fact_target: int64 ``[R]``, the index in :attr:`TOD3CapLite.fact_words` of the first fact word of each GT
            caption (-1: none, or no fact words set): the per-fact readout of the positive control.
        fact_forced: int64 ``[R]``, the fact word the captioner ranks first among all fact words at that position,
            teacher-forced (a forced choice; -1 where ``fact_target`` is).
        fact_nll: float64 ``[R]``, the cross-entropy at that position (NaN where ``fact_target`` is -1).
        probe_features: float32 ``[R, D]``, the object token at the output of Q-Former block
            :attr:`TOD3CapLite.probe_layer` (1-based ℓ, BLA's q_ℓ) in the teacher-forced pass (``[R, 0]`` if unset).
    """

    sample_index: torch.Tensor
    gt_index: torch.Tensor
    captions: list[str]
    references: list[str]
    nll: torch.Tensor
    num_tokens: torch.Tensor
    fact_target: torch.Tensor | None = None
    fact_forced: torch.Tensor | None = None
    fact_nll: torch.Tensor | None = None
    probe_features: torch.Tensor | None = None


MATCH_DISTANCE = 2.0
"""Metres: a GT object's matched detection is its nearest query whose predicted centre is at most this far."""

GT_BOX_ROWS_PER_CALL = 64
"""Objects per caption-head call in :meth:`TOD3CapLite.caption_gt_boxes` (bounds the ``[R, T, V]`` logits)."""


def decode_detections(
    cls_scores: torch.Tensor, bbox_preds: torch.Tensor, num_boxes: int
) -> list[dict[str, torch.Tensor]]:
    """The boxes TOD3Cap captions: the top ``num_boxes`` (query, class) pairs per sample.

    The sigmoid class scores ``[Q, C]`` are flattened and ranked, so one query may appear with
    several classes; no threshold and no range filter (TOD3Cap's ``bevformer.py`` captions the
    top 64 pairs). The boxes for the detection metrics come from :attr:`TOD3CapLite.detection_coder`.

    Args:
        cls_scores: ``[B, Q, num_classes]`` logits (last decoder layer).
        bbox_preds: ``[B, Q, 10]`` box codes.
        num_boxes: pairs kept per sample (at most ``Q * num_classes``).

    Returns:
        Per sample ``{"boxes": [K, 9] decoded, "scores": [K], "labels": [K] int64,
        "query_index": [K] int64, "box_codes": [K, 10]}``, sorted by score.

    Raises:
        MTAConfigError: if ``num_boxes`` is not a positive int.
    """
    if isinstance(num_boxes, bool) or int(num_boxes) != num_boxes or num_boxes < 1:
        raise MTAConfigError(
            f"Expected `num_boxes` (build config `num_predictions`) to be a positive int, got {num_boxes!r}"
        )
    return NMSFreeCoder(max_num=int(num_boxes), post_center_range=None).decode(cls_scores, bbox_preds)


def caption_token_ids(
    tokenizer: Any, captions: Sequence[str], max_tokens: int, has_caption: Sequence[bool] | None = None
) -> list[list[int]]:
    """The captioner's token rows: ``<s> caption[:max_tokens] </s>``, or ``<s>`` alone where ``has_caption`` is
    false. Stage-0 language-model pretraining (:mod:`mta_plugin.reference.stages`) tokenizes with it too."""
    encoded = tokenizer(list(captions), add_special_tokens=False)["input_ids"]
    keep = [True] * len(encoded) if has_caption is None else list(has_caption)
    return [[tokenizer.bos_token_id, *([*ids[:max_tokens], tokenizer.eos_token_id] if has else [])]
            for ids, has in zip(encoded, keep)]


class TOD3CapLite(nn.Module):
    """Detector (``img_backbone`` + ``pts_bbox_head``) and captioner (``caption_head``).

    Build it with :func:`mta_plugin.reference.build_reference_stack`; the constructor takes
    the three modules so that Hydra can also instantiate them one by one.

    Args:
        img_backbone: image CNN, ``[N, 3, H, W]`` → ``[N, C, h, w]``.
        pts_bbox_head: the BEV detection head.
        caption_head: the LLaMA-Adapter captioner.
        tokenizer: the caption tokenizer (bos / eos / pad ids are read from it).
        captions_per_sample: M, captioned objects per sample and step (TOD3Cap: 8).
        max_caption_tokens: captions are truncated to this many tokens (before ``</s>``).
        box_input: ``"pred"`` (default) or ``"gt"`` box token while training (module docstring).
        caption_sampling: ``"random"`` (a random subset when more than M objects are matched,
            in training mode) or ``"first"`` (the M lowest GT indices).
        num_predictions: default K of :meth:`predict`: the (query, class) pairs captioned
            (TOD3Cap: 64).
        detection_coder: how :meth:`predict` decodes the boxes for the detection metrics
            (default :class:`~mta_plugin.reference.nms_free_coder.NMSFreeCoder`: BEVFormer's
            top 300 query × class pairs inside its post-center range).
        oracle_colour: the oracle of the positive control: hand the caption head each object's paint
            colour, read from its GT caption (:func:`~mta_plugin.data.synthetic.paint.colour_index`), as
            its fact index (the head needs ``num_facts``). Detections captioned at inference get 0 (unknown).
    """

    def __init__(
        self,
        img_backbone: nn.Module,
        pts_bbox_head: nn.Module,
        caption_head: nn.Module,
        tokenizer: Any,
        captions_per_sample: int = 8,
        max_caption_tokens: int = 40,
        box_input: str = "pred",
        caption_sampling: str = "random",
        num_predictions: int = 10,
        detection_coder: NMSFreeCoder | None = None,
        oracle_colour: bool = False,
    ) -> None:
        super().__init__()
        _check_model_args(captions_per_sample, max_caption_tokens, box_input, caption_sampling)
        for name in ("bos_token_id", "eos_token_id", "pad_token_id"):
            if getattr(tokenizer, name, None) is None:
                raise MTAConfigError(f"Expected `tokenizer.{name}` to be set, got None")
        self.img_backbone = img_backbone
        self.pts_bbox_head = pts_bbox_head
        self.caption_head = caption_head
        self.tokenizer = tokenizer
        self.captions_per_sample = int(captions_per_sample)
        self.max_caption_tokens = int(max_caption_tokens)
        self.box_input = box_input
        self.caption_sampling = caption_sampling
        self.num_predictions = int(num_predictions)
        self.detection_coder = NMSFreeCoder() if detection_coder is None else detection_coder
        if oracle_colour and getattr(caption_head, "fact_embed", None) is None:
            raise MTAConfigError("Expected a caption head with `num_facts` > 0 for `oracle_colour`, got none")
        self.oracle_colour = bool(oracle_colour)
        self.fact_words: tuple[str, ...] = ()
        """Words of one fact (the paint colours) read out per GT caption by :meth:`caption_gt_boxes`; () for none."""
        self.probe_layer: int | None = None
        """1-based Q-Former block whose object token :meth:`caption_gt_boxes` returns (``probe_features``)."""

    def caption_facts(self, captions: Sequence[str], device: torch.device) -> torch.Tensor | None:
        """The oracle fact index of each caption row (its paint colour), or None without ``oracle_colour``."""
        if not self.oracle_colour:
            return None
        from mta_plugin.data.synthetic.paint import colour_index

        return torch.tensor(colour_index(captions), dtype=torch.long, device=device)

    # ------------------------------------------------------------------ detector
    def extract_feat(self, images: torch.Tensor) -> torch.Tensor:
        """``[B, N, 3, H, W]`` images → ``[B, N, C, h, w]`` features (shared backbone)."""
        batch, cams = images.shape[:2]
        feats = self.img_backbone(images.flatten(0, 1))
        return feats.reshape(batch, cams, *feats.shape[1:])

    def _detect(
        self, images: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor, caption_map: bool = False
    ) -> dict[str, torch.Tensor | None]:
        """The detection head's output; with ``caption_map`` also the map the caption head reads (``"caption_map"``:
        the BEV ``[B, C, H, W]``, with ``object_token="box+lift"`` the lift's channels after it, with
        ``"box+image"`` / ``"box+lift+image"`` a :class:`~mta_plugin.reference.caption_head.CaptionMap` of that and
        the cameras)."""
        _check_cameras(images, intrinsics, cam2ego)
        hw = tuple(images.shape[-2:])
        object_token = self.caption_head.object_token
        if caption_map and object_token in IMAGE_TOKENS:
            batch, cams = images.shape[:2]
            feats, first = self.img_backbone.forward_with_first_stage(images.flatten(0, 1))
            feats = feats.reshape(batch, cams, *feats.shape[1:])
            first = first.reshape(batch, cams, *first.shape[1:])
        else:
            feats = self.extract_feat(images)
        det = self.pts_bbox_head(feats, intrinsics, cam2ego, hw)
        if caption_map:
            bev = self.bev_map(det["bev_embed"])
            if object_token in LIFT_TOKENS:
                lifted = self.pts_bbox_head.transformer.encoder.lift(feats, intrinsics, cam2ego, hw)
                bev = torch.cat([bev, lifted], dim=1)
            if object_token in IMAGE_TOKENS:
                bev = CaptionMap(bev, first, intrinsics, cam2ego, hw)
            det = {**det, "caption_map": bev}
        return det

    def forward(
        self, images: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """The inference graph (detector only; the caption head is not touched).

        Args:
            images: float32 ``[B, 6, 3, H, W]`` in [0, 1].
            intrinsics: float32 ``[B, 6, 3, 3]``.
            cam2ego: float32 ``[B, 6, 4, 4]``.

        Returns:
            ``bev_embed`` ``(H*W, B, C)``, ``all_cls_scores`` / ``all_bbox_preds``
            ``(L, B, Q, ·)`` and the last layer's ``cls_scores`` ``[B, Q, 10]`` (logits) and
            ``bbox_preds`` ``[B, Q, 10]`` (box codes, metric centres).
        """
        det = self._detect(images, intrinsics, cam2ego)
        return {
            "bev_embed": det["bev_embed"],
            "all_cls_scores": det["all_cls_scores"],
            "all_bbox_preds": det["all_bbox_preds"],
            "cls_scores": det["all_cls_scores"][-1],
            "bbox_preds": det["all_bbox_preds"][-1],
        }

    def bev_map(self, bev_embed: torch.Tensor) -> torch.Tensor:
        """``(H*W, B, C)`` ``bev_embed`` → ``[B, C, H, W]``."""
        head = self.pts_bbox_head
        return bev_embed.permute(1, 2, 0).reshape(bev_embed.shape[1], -1, head.bev_h, head.bev_w)

    # ------------------------------------------------------------------ training
    def forward_train(self, batch: dict[str, Any]) -> TrainOutput:
        """One training forward of the whole stack (one detector pass, one caption pass).

        Args:
            batch: the batch dict (``images``, ``intrinsics``, ``cam2ego``, ``gt_boxes``,
                ``gt_labels``, ``gt_captions``, ...).

        Returns:
            A :class:`TrainOutput`.
        """
        _check_targets(batch)
        images = batch["images"]
        device = images.device
        gt_boxes = [b.to(device=device, dtype=images.dtype) for b in batch["gt_boxes"]]
        gt_labels = [lab.to(device=device, dtype=torch.long) for lab in batch["gt_labels"]]
        det = self._detect(images, batch["intrinsics"], batch["cam2ego"], caption_map=True)
        caption_map = det.pop("caption_map")
        losses, assignment = self.pts_bbox_head.loss(gt_boxes, gt_labels, det)
        rows = self.select_caption_objects(assignment, batch["gt_captions"])
        box_codes = self._box_tokens(rows, gt_boxes, det["all_bbox_preds"][-1])
        input_ids, text_mask, lengths = self.tokenize_captions(rows.captions, rows.has_caption)
        llm_output = self.caption_head(
            caption_map, box_codes, rows.sample_index, input_ids, text_mask,
            facts=self.caption_facts(rows.captions, device),
        )
        caption_mask, target_ids = self._caption_positions(input_ids, lengths)
        losses["loss_lm"] = _lm_loss(llm_output.logits, target_ids, caption_mask & rows.valid[:, None])
        targets = {
            "captions": rows.captions,
            "query_index": torch.stack([rows.sample_index, rows.query_index], dim=1),
            "caption_mask": caption_mask,
            "valid": rows.valid,
            "target_ids": target_ids,
            "gt_index": rows.gt_index,
        }
        return TrainOutput(losses, targets, det, llm_output, assignment)

    def select_caption_objects(
        self, assignment: Sequence[Assignment], gt_captions: Sequence[Sequence[str]]
    ) -> CaptionRows:
        """Pick M matched, captioned GT objects per sample (repeats / padding marked invalid)."""
        m = self.captions_per_sample
        device = assignment[0].query_index.device if assignment else torch.device("cpu")
        cols: dict[str, list] = {k: [] for k in ("sample", "query", "gt", "valid", "has")}
        captions: list[str] = []
        for b, match in enumerate(assignment):
            keep = [i for i, g in enumerate(match.gt_index.tolist()) if gt_captions[b][g].strip()]
            if self.training and self.caption_sampling == "random" and len(keep) > m:
                keep = [keep[i] for i in torch.randperm(len(keep))[:m].tolist()]
            for r in range(m):
                has = bool(keep)
                pos = keep[r % len(keep)] if has else 0
                gt = int(match.gt_index[pos]) if has else -1
                cols["sample"].append(b)
                cols["query"].append(int(match.query_index[pos]) if has else 0)
                cols["gt"].append(gt)
                cols["valid"].append(has and r < len(keep))
                cols["has"].append(has)
                captions.append(gt_captions[b][gt] if has else "")
        as_long = lambda v: torch.tensor(v, dtype=torch.long, device=device)  # noqa: E731
        as_bool = lambda v: torch.tensor(v, dtype=torch.bool, device=device)  # noqa: E731
        return CaptionRows(
            as_long(cols["sample"]), as_long(cols["query"]), as_long(cols["gt"]),
            as_bool(cols["valid"]), as_bool(cols["has"]), captions,
        )

    def _box_tokens(
        self, rows: CaptionRows, gt_boxes: Sequence[torch.Tensor], last_bbox_preds: torch.Tensor
    ) -> torch.Tensor:
        if self.box_input == "pred":
            return last_bbox_preds[rows.sample_index, rows.query_index]
        return _gt_box_codes(gt_boxes, rows.sample_index.tolist(), rows.gt_index.tolist(), last_bbox_preds)

    def tokenize_captions(
        self, captions: Sequence[str], has_caption: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``<s> caption </s> <pad>...`` ids ``[R, S]``, attention mask ``[R, S]`` and the number
        of supervised tokens per row (caption tokens + ``</s>``; 0 for rows without caption)."""
        tok = self.tokenizer
        rows = caption_token_ids(tok, captions, self.max_caption_tokens, has_caption.tolist())
        width = max(len(r) for r in rows)
        device = has_caption.device
        input_ids = torch.full((len(rows), width), tok.pad_token_id, dtype=torch.long, device=device)
        text_mask = torch.zeros((len(rows), width), dtype=torch.long, device=device)
        for r, ids in enumerate(rows):
            input_ids[r, : len(ids)] = torch.tensor(ids, dtype=torch.long, device=device)
            text_mask[r, : len(ids)] = 1
        lengths = torch.tensor([len(r) - 1 for r in rows], dtype=torch.long, device=device)
        return input_ids, text_mask, lengths

    def _caption_positions(
        self, input_ids: torch.Tensor, lengths: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``caption_mask`` and ``target_ids`` ``[R, P + S]`` aligned with the LLM logits."""
        prefix = self.caption_head.prefix_len
        rows, width = input_ids.shape
        positions = torch.arange(prefix + width, device=input_ids.device)
        text_pos = positions - prefix
        mask = (text_pos >= 0) & (text_pos < lengths[:, None])
        shifted = torch.full((rows, prefix + width), IGNORE_INDEX, dtype=torch.long, device=input_ids.device)
        shifted[:, prefix : prefix + width - 1] = input_ids[:, 1:]
        target_ids = torch.where(mask, shifted, torch.full_like(shifted, IGNORE_INDEX))
        return mask, target_ids

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict(
        self,
        batch: dict[str, Any],
        max_new_tokens: int = 32,
        top_p: float | None = None,
        temperature: float = 1.0,
        num_boxes: int | None = None,
        gt_box_captions: bool = False,
        gt_box_max_objects: int | None = None,
        matched_captions: bool = False,
    ) -> list[dict[str, Any]]:
        """Detect and caption, as BEVFormer evaluates and TOD3Cap captions.

        Two box sets per sample, both read from the last decoder layer's flattened
        ``[Q, C]`` sigmoid scores: the K top (query, class) pairs, each captioned
        (:func:`decode_detections`), and the boxes for the detection metrics, decoded by
        :attr:`detection_coder` (BEVFormer: top 300 pairs, post-center range).

        Args:
            batch: a batch dict (only ``images``, ``intrinsics``, ``cam2ego`` are read).
            max_new_tokens: longest caption.
            top_p: ``None`` for greedy decoding, else nucleus sampling with this mass.
            temperature: sampling temperature (only with ``top_p``).
            num_boxes: K (default ``num_predictions``).
            gt_box_captions: also caption the GT objects from their GT boxes and score their GT
                captions teacher-forced, on the same BEV (:meth:`caption_gt_boxes`; reads
                ``gt_boxes`` and ``gt_captions`` too).
            gt_box_max_objects: at most this many GT objects per sample for ``gt_box_captions``
                (``None``: all with a caption), and for ``matched_captions``.
            matched_captions: also caption each captioned GT object's matched detection (the query whose
                predicted centre is nearest, within :data:`MATCH_DISTANCE` m) from that query's predicted box
                (:meth:`caption_matched_detections`).

        Returns:
            Per sample the captioned pairs ``{"boxes": [K, 9], "scores": [K], "labels": [K],
            "query_index": [K], "captions": list[str]}`` and the detections ``"det_boxes"``
            ``[N, 9]``, ``"det_scores"`` ``[N]``, ``"det_labels"`` ``[N]``, ``"det_query_index"``
            ``[N]`` (what :class:`~mta_plugin.reference.detection_metric.ReferenceDetection`
            scores). With ``gt_box_captions``, also ``"gt_box_index"`` ``[G]`` (the captioned GT
            objects), ``"gt_box_captions"`` (G generated captions), ``"gt_box_nll"`` ``[G]`` float64
            and ``"gt_box_tokens"`` ``[G]`` (what
            :class:`~mta_plugin.metrics.GTBoxCaptioning` scores), and with the model's :attr:`fact_words` /
            :attr:`probe_layer` set ``"gt_box_fact_target"``, ``"gt_box_fact_forced"``, ``"gt_box_fact_nll"`` and
            ``"gt_box_probe"`` (:class:`~mta_plugin.metrics.FactReadout`). With ``matched_captions``,
            ``"matched_gt_index"`` ``[K]``, ``"matched_labels"`` ``[K]`` (the query's top-1 class) and
            ``"matched_captions"`` (:class:`~mta_plugin.metrics.DetectionCaptionAgreement`).
        """
        _check_generation(max_new_tokens, top_p, temperature)
        was_training = self.training
        self.eval()
        try:
            det = self._detect(batch["images"], batch["intrinsics"], batch["cam2ego"], caption_map=True)
            k = self.num_predictions if num_boxes is None else int(num_boxes)
            cls_scores, bbox_preds = det["all_cls_scores"][-1], det["all_bbox_preds"][-1]
            results = decode_detections(cls_scores, bbox_preds, k)
            detections = self.detection_coder.decode(cls_scores, bbox_preds)
            texts = self._caption_detections(det["caption_map"], results, max_new_tokens, top_p, temperature)
            from_gt = None
            if gt_box_captions:
                # its own RNG stream: with top_p sampling, the detections' captions of later batches stay
                # the same whether GT-box captions are on or off
                device = det["bev_embed"].device
                with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                    from_gt = self.caption_gt_boxes(batch, gt_box_max_objects, max_new_tokens, top_p, temperature,
                                                    caption_map=det["caption_map"])
            matched = None
            if matched_captions:
                device = det["bev_embed"].device
                with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                    matched = self.caption_matched_detections(batch, det, gt_box_max_objects,
                                                              (max_new_tokens, top_p, temperature))
        finally:
            self.train(was_training)
        for b, (result, found) in enumerate(zip(results, detections)):
            n = result["scores"].shape[0]
            result["captions"], texts = texts[:n], texts[n:]
            del result["box_codes"]
            result.update({f"det_{key}": found[key] for key in ("boxes", "scores", "labels", "query_index")})
            if from_gt is not None:
                result.update(_gt_box_fields(from_gt, b))
            if matched is not None:
                result.update(matched[b])
        return results

    def caption_matched_detections(
        self, batch: dict[str, Any], det: dict[str, Any], max_objects: int | None,
        generation: tuple[int, float | None, float],
    ) -> list[dict[str, Any]]:
        """Per sample, each captioned GT object's nearest query (centre within :data:`MATCH_DISTANCE` m), that
        query's top-1 class and its caption from its predicted box: ``matched_gt_index``, ``matched_labels``,
        ``matched_captions``."""
        cls_scores, bbox_preds = det["all_cls_scores"][-1], det["all_bbox_preds"][-1]
        device = bbox_preds.device
        sample, gt, query = [], [], []
        for b, caps in enumerate(batch["gt_captions"]):
            keep = [g for g, c in enumerate(caps) if c.strip()][:max_objects]
            if not keep:
                continue
            centres = batch["gt_boxes"][b].to(device=device, dtype=bbox_preds.dtype)[keep, :2]
            nearest, q = torch.cdist(centres, bbox_preds[b, :, :2]).min(dim=1)
            for g, d, qq in zip(keep, nearest.tolist(), q.tolist()):
                if d <= MATCH_DISTANCE:
                    sample.append(b)
                    gt.append(g)
                    query.append(qq)
        sample_t = torch.tensor(sample, dtype=torch.long, device=device)
        query_t = torch.tensor(query, dtype=torch.long, device=device)
        labels = cls_scores[sample_t, query_t].argmax(dim=-1)
        texts = (self._generate_texts(det["caption_map"], bbox_preds[sample_t, query_t], sample_t,
                                      *generation) if sample else [])
        out = []
        for b in range(len(batch["gt_captions"])):
            rows = [r for r, s in enumerate(sample) if s == b]
            out.append({"matched_gt_index": torch.tensor([gt[r] for r in rows], dtype=torch.long),
                        "matched_labels": labels[rows].cpu(), "matched_captions": [texts[r] for r in rows]})
        return out

    def _caption_detections(
        self,
        caption_map: torch.Tensor,
        results: list[dict[str, torch.Tensor]],
        max_new_tokens: int,
        top_p: float | None,
        temperature: float,
    ) -> list[str]:
        codes = torch.cat([r["box_codes"] for r in results])
        sample_index = torch.cat(
            [torch.full((r["box_codes"].shape[0],), b, dtype=torch.long) for b, r in enumerate(results)]
        ).to(codes.device)
        if codes.shape[0] == 0:
            return []
        return self._generate_texts(caption_map, codes, sample_index, max_new_tokens, top_p, temperature)

    def _generate_texts(
        self,
        bev: torch.Tensor,
        codes: torch.Tensor,
        sample_index: torch.Tensor,
        max_new_tokens: int,
        top_p: float | None,
        temperature: float,
        facts: torch.Tensor | None = None,
    ) -> list[str]:
        """Generated captions (up to ``</s>``, special tokens dropped) of the objects ``codes`` ``[R, 10]``."""
        tok = self.tokenizer
        generated = self.caption_head.generate(
            bev, codes, sample_index, tok.bos_token_id, tok.eos_token_id, tok.pad_token_id, max_new_tokens,
            top_p, temperature, facts=facts,
        )
        texts = []
        for ids in generated.tolist():
            if tok.eos_token_id in ids:
                ids = ids[: ids.index(tok.eos_token_id)]
            texts.append(tok.decode(ids, skip_special_tokens=True).strip())
        return texts

    @torch.no_grad()
    def caption_gt_boxes(
        self,
        batch: dict[str, Any],
        max_objects: int | None = None,
        max_new_tokens: int = 32,
        top_p: float | None = None,
        temperature: float = 1.0,
        generate: bool = True,
        bev_embed: torch.Tensor | None = None,
        caption_map: torch.Tensor | None = None,
    ) -> GTBoxCaptions:
        """Caption the GT objects from their GT boxes, and score their GT captions teacher-forced.

        What the captioner makes of a perfectly localised object, apart from the detector's recall:
        every GT object with a non-empty caption (at most ``max_objects`` per sample, lowest GT index
        first) gets the box token of its GT box (:func:`~mta_plugin.boxes.encode_boxes`, as
        ``box_input="gt"`` trains) and the sample's BEV, i.e. the visual prefix of training. The
        captions are generated as :meth:`predict` generates them; the NLL is the LM loss's
        cross-entropy (same tokens, same positions) summed per object.

        Args:
            batch: a batch dict (``images``, ``intrinsics``, ``cam2ego``, ``gt_boxes``, ``gt_captions``).
            max_objects: objects per sample (``None``: all with a caption).
            max_new_tokens: longest generated caption.
            top_p: ``None`` for greedy decoding, else nucleus sampling with this mass.
            temperature: sampling temperature (only with ``top_p``).
            generate: generate captions (``False``: only the NLL; ``captions`` is empty).
            bev_embed: the detector's ``bev_embed`` of this batch, if already computed (no second pass).
            caption_map: the caption head's input map of this batch (``_detect(..., caption_map=True)``), if already
                computed; it takes precedence over ``bev_embed``.

        Returns:
            A :class:`GTBoxCaptions`.

        Raises:
            MTAConfigError: if ``max_objects`` is not ``None`` or a positive int.
        """
        if max_objects is not None and (isinstance(max_objects, bool) or int(max_objects) != max_objects
                                        or max_objects < 1):
            raise MTAConfigError(f"Expected `max_objects` to be None or a positive int, got {max_objects!r}")
        _check_generation(max_new_tokens, top_p, temperature)
        _check_targets(batch)
        was_training = self.training
        self.eval()
        try:
            # the BEV alone does not make the map of an object token that reads the lift or the cameras
            if caption_map is None and (bev_embed is None or self.caption_head.object_token not in ("box", "box+bev")):
                caption_map = self._detect(batch["images"], batch["intrinsics"], batch["cam2ego"],
                                           caption_map=True)["caption_map"]
            elif caption_map is None:
                caption_map = self.bev_map(bev_embed)
            return self._caption_gt_rows(batch, caption_map, max_objects, generate,
                                         (max_new_tokens, top_p, temperature))
        finally:
            self.train(was_training)

    def _caption_gt_rows(
        self, batch: dict[str, Any], bev: torch.Tensor | CaptionMap, max_objects: int | None, generate: bool,
        generation: tuple[int, float | None, float],
    ) -> GTBoxCaptions:
        device = bev.device
        sample, gt, refs = [], [], []
        for b, caps in enumerate(batch["gt_captions"]):
            keep = [g for g, c in enumerate(caps) if c.strip()][:max_objects]
            sample += [b] * len(keep)
            gt += keep
            refs += [caps[g] for g in keep]
        sample_index = torch.tensor(sample, dtype=torch.long, device=device)
        gt_index = torch.tensor(gt, dtype=torch.long, device=device)
        boxes = [boxes.to(device=device, dtype=bev.dtype) for boxes in batch["gt_boxes"]]
        codes = _gt_box_codes(boxes, sample, gt, bev.bev if isinstance(bev, CaptionMap) else bev)
        texts: list[str] = []
        parts: dict[str, list[torch.Tensor]] = {}
        for lo in range(0, len(gt), GT_BOX_ROWS_PER_CALL):
            rows = slice(lo, lo + GT_BOX_ROWS_PER_CALL)
            chunk = (bev, codes[rows], sample_index[rows])
            if generate:
                texts += self._generate_texts(*chunk, *generation, facts=self.caption_facts(refs[rows], device))
            for key, value in self._teacher_forced_nll(*chunk, refs[rows]).items():
                parts.setdefault(key, []).append(value)
        if not parts:  # no captioned GT object in the batch
            parts = {key: [value] for key, value in self._teacher_forced_nll_empty(device).items()}
        fields = {key: torch.cat(values) for key, values in parts.items()}
        return GTBoxCaptions(sample_index, gt_index, texts, refs, **fields)

    def _teacher_forced_nll_empty(self, device: torch.device) -> dict[str, torch.Tensor]:
        """The fields of :meth:`_teacher_forced_nll` for zero rows."""
        width = self.caption_head.box_proj.out_features if self.probe_layer is not None else 0
        return {"nll": torch.zeros(0, dtype=torch.float64, device=device),
                "num_tokens": torch.zeros(0, dtype=torch.long, device=device),
                "fact_target": torch.zeros(0, dtype=torch.long, device=device),
                "fact_forced": torch.zeros(0, dtype=torch.long, device=device),
                "fact_nll": torch.zeros(0, dtype=torch.float64, device=device),
                "probe_features": torch.zeros((0, width), dtype=torch.float32, device=device)}

    def _teacher_forced_nll(
        self, bev: torch.Tensor, codes: torch.Tensor, sample_index: torch.Tensor, captions: list[str]
    ) -> dict[str, torch.Tensor]:
        """Of each caption given its object: the summed cross-entropy ``nll`` ``[R]`` (float64), the token count
        ``num_tokens`` ``[R]``, the fact readout (``fact_*``) and the probed object token (``probe_features``)."""
        has_caption = torch.ones(len(captions), dtype=torch.bool, device=codes.device)
        input_ids, text_mask, lengths = self.tokenize_captions(captions, has_caption)
        captured: list[torch.Tensor] = []
        handle = None
        if self.probe_layer is not None:
            block = self.caption_head.visual_blocks[self.probe_layer - 1]
            handle = block.register_forward_hook(lambda _m, _i, out: captured.append(out[:, 0].detach().float()))
        try:
            logits = self.caption_head(bev, codes, sample_index, input_ids, text_mask,
                                       facts=self.caption_facts(captions, codes.device)).logits
        finally:
            if handle is not None:
                handle.remove()
        mask, target_ids = self._caption_positions(input_ids, lengths)
        ce = F.cross_entropy(logits.float().flatten(0, 1), target_ids.flatten(), ignore_index=IGNORE_INDEX,
                             reduction="none").view(target_ids.shape)
        out = {"nll": ce.sum(dim=1, dtype=torch.float64), "num_tokens": mask.sum(dim=1)}
        out.update(self._fact_readout(logits, target_ids, ce))
        out["probe_features"] = captured[0] if captured else logits.new_zeros((len(captions), 0))
        return out

    def fact_token_ids(self) -> list[int]:
        """The token id of each of :attr:`fact_words` (each must be one token of the captioner's tokenizer)."""
        ids = []
        for word in self.fact_words:
            encoded = self.tokenizer(word, add_special_tokens=False)["input_ids"]
            if len(encoded) != 1:
                raise MTAConfigError(
                    f"Expected the fact word {word!r} to be one token of the captioner's tokenizer, got {encoded}"
                )
            ids.append(int(encoded[0]))
        return ids

    def _fact_readout(
        self, logits: torch.Tensor, target_ids: torch.Tensor, ce: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """At the first position of each row whose target is a fact word: which one, the forced choice, the NLL."""
        rows = target_ids.shape[0]
        none = torch.full((rows,), -1, dtype=torch.long, device=target_ids.device)
        if not self.fact_words:
            return {"fact_target": none, "fact_forced": none.clone(),
                    "fact_nll": torch.full((rows,), math.nan, dtype=torch.float64, device=target_ids.device)}
        ids = torch.tensor(self.fact_token_ids(), dtype=torch.long, device=target_ids.device)
        is_fact = torch.isin(target_ids, ids)
        has = is_fact.any(dim=1)
        pos = is_fact.long().argmax(dim=1)  # the first fact position (0 where none: masked below)
        index = torch.arange(rows, device=target_ids.device)
        target = (target_ids[index, pos][:, None] == ids[None]).long().argmax(dim=1)
        forced = logits[index, pos][:, ids].argmax(dim=1)
        nll = ce[index, pos].to(torch.float64)
        return {"fact_target": torch.where(has, target, none), "fact_forced": torch.where(has, forced, none),
                "fact_nll": torch.where(has, nll, torch.full_like(nll, math.nan))}


def _gt_box_codes(
    gt_boxes: Sequence[torch.Tensor], sample: Sequence[int], gt: Sequence[int], like: torch.Tensor
) -> torch.Tensor:
    """Box codes ``[R, 10]`` of GT box ``gt[r]`` of sample ``sample[r]`` (zeros where ``gt[r] < 0``), NaN → 0
    (nuScenes GT may lack a velocity); ``like`` gives the dtype and device."""
    codes = like.new_zeros(len(gt), BOX_CODE_SIZE)
    for r, (b, g) in enumerate(zip(sample, gt)):
        if g >= 0:
            codes[r] = encode_boxes(gt_boxes[b][g])
    return torch.nan_to_num(codes, nan=0.0)


def _gt_box_fields(found: GTBoxCaptions, sample: int) -> dict[str, Any]:
    """Sample ``sample``'s part of ``found``, under the keys :meth:`TOD3CapLite.predict` returns."""
    rows = (found.sample_index == sample).nonzero().flatten()
    picked = rows.tolist()
    return {
        "gt_box_index": found.gt_index[rows],
        "gt_box_captions": [found.captions[r] for r in picked] if found.captions else [],
        "gt_box_nll": found.nll[rows],
        "gt_box_tokens": found.num_tokens[rows],
        "gt_box_fact_target": found.fact_target[rows],
        "gt_box_fact_forced": found.fact_forced[rows],
        "gt_box_fact_nll": found.fact_nll[rows],
        "gt_box_probe": found.probe_features[rows],
    }


def _lm_loss(logits: torch.Tensor, target_ids: torch.Tensor, select: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy over the selected positions (0 with a connected graph if none)."""
    if not bool(select.any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits[select].float(), target_ids[select])


def _check_model_args(m: int, max_tokens: int, box_input: str, sampling: str) -> None:
    if int(m) < 1:
        raise MTAConfigError(f"Expected `captions_per_sample` to be a positive int, got {m}")
    if int(max_tokens) < 1:
        raise MTAConfigError(f"Expected `max_caption_tokens` to be a positive int, got {max_tokens}")
    if box_input not in BOX_INPUTS:
        raise MTAConfigError(f"Expected `box_input` to be one of {BOX_INPUTS}, got {box_input!r}")
    if sampling not in CAPTION_SAMPLING:
        raise MTAConfigError(
            f"Expected `caption_sampling` to be one of {CAPTION_SAMPLING}, got {sampling!r}"
        )


def _check_generation(max_new_tokens: int, top_p: float | None, temperature: float) -> None:
    if int(max_new_tokens) < 1:
        raise MTAConfigError(f"Expected `max_new_tokens` to be a positive int, got {max_new_tokens}")
    if top_p is not None and not 0.0 < float(top_p) <= 1.0:
        raise MTAConfigError(f"Expected `top_p` to be None or in (0, 1], got {top_p}")
    if not (float(temperature) > 0.0 and math.isfinite(float(temperature))):
        raise MTAConfigError(f"Expected `temperature` to be a positive float, got {temperature}")


def _check_cameras(images: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor) -> None:
    if torch.jit.is_tracing():  # shapes are fixed by the example inputs of a trace (ONNX export)
        return
    if images.dim() != 5 or images.shape[2] != 3:
        raise ShapeError(f"Expected `images` to be [B, N, 3, H, W], got {tuple(images.shape)}")
    lead = tuple(images.shape[:2])
    if tuple(intrinsics.shape) != (*lead, 3, 3):
        raise ShapeError(
            f"Expected `intrinsics` to be [{lead[0]}, {lead[1]}, 3, 3], got {tuple(intrinsics.shape)}"
        )
    if tuple(cam2ego.shape) != (*lead, 4, 4):
        raise ShapeError(
            f"Expected `cam2ego` to be [{lead[0]}, {lead[1]}, 4, 4], got {tuple(cam2ego.shape)}"
        )


def _check_targets(batch: dict[str, Any]) -> None:
    required = ("images", "intrinsics", "cam2ego", "gt_boxes", "gt_labels", "gt_captions")
    missing = [k for k in required if k not in batch]
    if missing:
        raise DataFormatError(f"Expected the batch to have keys {list(required)}, missing {missing}")
    size = batch["images"].shape[0]
    for key in ("gt_boxes", "gt_labels", "gt_captions"):
        if len(batch[key]) != size:
            raise DataFormatError(
                f"Expected `batch[{key!r}]` to have {size} entries (the batch size), got "
                f"{len(batch[key])}"
            )
    for i, (boxes, labels, caps) in enumerate(
        zip(batch["gt_boxes"], batch["gt_labels"], batch["gt_captions"])
    ):
        if boxes.dim() != 2 or boxes.shape[1] != DECODED_BOX_SIZE:
            raise DataFormatError(
                f"Expected `batch['gt_boxes'][{i}]` to be [n, 9], got {tuple(boxes.shape)}"
            )
        n = boxes.shape[0]
        if tuple(labels.shape) != (n,) or len(caps) != n:
            raise DataFormatError(
                f"Expected `batch['gt_labels'][{i}]` to be [{n}] and `batch['gt_captions'][{i}]` "
                f"to hold {n} captions, got {tuple(labels.shape)} and {len(caps)}"
            )
        bad = [j for j, c in enumerate(caps) if not isinstance(c, str)]
        if bad:
            raise DataFormatError(
                f"Expected `batch['gt_captions'][{i}][{bad[0]}]` to be a str, got "
                f"{type(caps[bad[0]]).__name__}"
            )
