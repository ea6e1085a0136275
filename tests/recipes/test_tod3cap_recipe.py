"""The mmcv 1.x / TOD3Cap recipe (docs/recipes/tod3cap_mmcv.md) on a plain-torch stack of TOD3Cap's shape.

The recipe under mmcv 1.7.2's own runner is tested in tests/mmcv1 (its own environment,
``bash tests/mmcv1/run.sh``); the first test here checks, without mmcv, that every line the recipe tags
``# MTA`` is a line those tests run. This file needs no mmcv: the stack is plain torch with TOD3Cap's
module names and call pattern (read from jxbbb/TOD3Cap: ``BEVFormer.forward_pts_train`` /
``caption_head``, ``BEVFormerHead.loss``, ``LLaMA_adapter``), wrapped with the recipe's lines and the
library's helpers (``mta_plugin.integrations.mmcv`` imports without mmcv):

* ``pts_bbox_head`` returns BEVFormer's dict (``bev_embed`` [H·W, B, C], ``all_cls_scores`` [L, B, Q, 10],
  ``all_bbox_preds`` [L, B, Q, 10]); it is also called once under ``no_grad`` for the history BEV, as
  ``obtain_history_bev`` does; its ``loss`` runs a Hungarian assigner (scipy) and returns
  ``(loss_dict, sampling_results)`` whose entries carry ``pos_inds`` / ``pos_assigned_gt_inds``;
* ``caption_head`` (a detector method, as in TOD3Cap) calls ``llama_adapter`` ONCE PER SAMPLE on K
  matched positives (a random subset, or repeats when fewer than K) with the repeated BEV;
* ``llama_adapter``: Conv3d(k=1, stride 5) + BatchNorm3d over the BEV, ``bbox_query`` token,
  ``visual_blocks`` (8 blocks), ``visual_proj`` into ``adapter_query``, a frozen LLaMA-like ``llama``
  (``tok_embeddings``, ``layers``, ``norm``, ``output``) with trainable tanh gates; the LM loss is
  cross-entropy of ``output[:, :-1]`` against ``labels[:, 1:]`` with ``ignore_index=0``.

Tests: (i) training at batch 2 with ``call: all``; (ii) the MTA loss of the per-sample loop equals the
one of the same stack calling the adapter once on the batched rows; (iii) DDP on gloo, 2 processes,
``find_unused_parameters=True``; (iv) export through ``inference_state_dict`` / ``compare_to_bare``.
"""

from __future__ import annotations

import json
import math
import re
import socket
import warnings
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import pytest
import torch
import torch.multiprocessing as mp
import yaml
from scipy.optimize import linear_sum_assignment
from torch import nn
from torch.nn import functional as F

from mta_plugin import compare_to_bare, inference_state_dict
from mta_plugin.integrations.mmcv import attach_mta, mta_loss_dict, mta_step_inputs
from mta_plugin.text import HashingTextEncoder

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "recipes" / "tod3cap_mmcv.md"
RECIPE = ROOT / "examples" / "recipes" / "tod3cap.yaml"
# the files the real mmcv 1.7.2 runner runs the recipe's lines from (tests/mmcv1, their own environment)
MMCV_RUN = (ROOT / "tests" / "mmcv1" / "_mmcv_stack.py", ROOT / "tests" / "mmcv1" / "tod3cap_stage3_mta.py")

NUM_CLASSES, CODE, NUM_QUERY, DEC_LAYERS = 10, 10, 16, 2  # TOD3Cap: 10 classes, 10-d codes, 900 queries, 6 layers
BEV, BEV_DIM = 10, 16  # a 10 x 10 BEV (TOD3Cap: 50 x 50 x 256); Conv3d stride 5 -> 2 x 2 = 4 BEV tokens
V_EMBED, V_DEPTH, LM_DIM, VOCAB = 24, 8, 16, 40  # TOD3Cap: 768, 8 blocks, 4096, 32,000
QUERY_LEN, QUERY_LAYER, LM_LAYERS, K = 2, 2, 3, 4  # TOD3Cap: 10, 31 of 32 layers, 8 positives per sample
PROMPT = [1, 3, 4]  # <s> + the instruction's tokens (label 0: not supervised)
EOS = 2


# ----------------------------------------------------------------------------- the stack of TOD3Cap's shape
def tokenize(caption: str) -> list[int]:
    """``<s>`` + prompt + the caption's words (hashed into the vocabulary) + ``</s>``."""
    words = [5 + sum(map(ord, w)) % (VOCAB - 5) for w in caption.lower().split()]
    return PROMPT + words + [EOS]


def encode_captions(captions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """Tokens and labels ``[n, T]`` of one sample, as TOD3Cap's ``cap_pipeline``: pad 0, prompt labels 0."""
    ids = [tokenize(c) for c in captions]
    width = max((len(t) for t in ids), default=len(PROMPT) + 1)
    tokens = torch.zeros(len(ids), width, dtype=torch.long)
    for row, t in enumerate(ids):
        tokens[row, : len(t)] = torch.tensor(t)
    labels = tokens.clone()
    labels[:, : len(PROMPT)] = 0
    return tokens, labels


class SamplingResult:
    """What mmdet's sampler gives BEVFormer: matched queries (ascending) and their GT indices."""

    def __init__(self, pos_inds: torch.Tensor, pos_assigned_gt_inds: torch.Tensor) -> None:
        self.pos_inds = pos_inds
        self.pos_assigned_gt_inds = pos_assigned_gt_inds


class DecoderLayer(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(BEV_DIM, 2, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(BEV_DIM, 32), nn.ReLU(), nn.Linear(32, BEV_DIM))
        self.norm1, self.norm2 = nn.LayerNorm(BEV_DIM), nn.LayerNorm(BEV_DIM)

    def forward(self, queries: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
        queries = self.norm1(queries + self.attn(queries, bev, bev, need_weights=False)[0])
        return self.norm2(queries + self.ffn(queries))


class TinyBEVFormerHead(nn.Module):
    """BEVFormerHead's interface: ``forward`` -> dict, ``loss`` -> ``(loss_dict, sampling_results)``."""

    def __init__(self) -> None:
        super().__init__()
        self.bev_embedding = nn.Parameter(torch.randn(BEV * BEV, BEV_DIM) * 0.1)
        self.query_embedding = nn.Embedding(NUM_QUERY, BEV_DIM)
        self.encoder = nn.Linear(BEV_DIM, BEV_DIM)
        self.decoder = nn.ModuleList(DecoderLayer() for _ in range(DEC_LAYERS))
        self.cls_branches = nn.ModuleList(nn.Linear(BEV_DIM, NUM_CLASSES) for _ in range(DEC_LAYERS))
        self.reg_branches = nn.ModuleList(nn.Linear(BEV_DIM, CODE) for _ in range(DEC_LAYERS))

    def forward(self, img_feats: torch.Tensor, prev_bev: torch.Tensor | None = None, only_bev: bool = False) -> Any:
        cells = F.adaptive_avg_pool2d(img_feats, BEV).flatten(2).transpose(1, 2)  # [B, H*W, C]
        bev = torch.tanh(self.encoder(cells + self.bev_embedding))
        if prev_bev is not None:
            bev = bev + 0.1 * prev_bev.transpose(0, 1)
        bev_embed = bev.transpose(0, 1)  # [H*W, B, C], BEVFormer's layout
        if only_bev:
            return bev_embed
        hs = self.query_embedding.weight.expand(bev.shape[0], -1, -1)
        cls_scores, bbox_preds = [], []
        for layer, cls_branch, reg_branch in zip(self.decoder, self.cls_branches, self.reg_branches):
            hs = layer(hs, bev)
            cls_scores.append(cls_branch(hs))
            bbox_preds.append(reg_branch(hs))
        return {"bev_embed": bev_embed, "all_cls_scores": torch.stack(cls_scores),
                "all_bbox_preds": torch.stack(bbox_preds), "enc_cls_scores": None, "enc_bbox_preds": None}

    def loss(self, gt_bboxes_list: list[torch.Tensor], gt_labels_list: list[torch.Tensor],
             preds_dicts: dict[str, Any]) -> tuple[dict[str, torch.Tensor], list[list[SamplingResult]]]:
        """Per decoder layer and sample: Hungarian matching (class + L1 box cost), BCE and L1 losses."""
        losses: dict[str, torch.Tensor] = {}
        sampling_results = []
        layers = len(preds_dicts["all_cls_scores"])
        layer_outputs = zip(preds_dicts["all_cls_scores"], preds_dicts["all_bbox_preds"])
        for lvl, (cls_scores, bbox_preds) in enumerate(layer_outputs):
            results, loss_cls, loss_bbox = [], 0.0, 0.0
            samples = zip(cls_scores, bbox_preds, gt_bboxes_list, gt_labels_list)
            for cls_score, bbox_pred, gt_bboxes, gt_labels in samples:
                cost = -cls_score.sigmoid()[:, gt_labels] + torch.cdist(bbox_pred[:, :8], gt_bboxes[:, :8], p=1)
                rows, cols = linear_sum_assignment(cost.detach().numpy())  # rows ascending, as mmdet's pos_inds
                result = SamplingResult(torch.as_tensor(rows).long(), torch.as_tensor(cols).long())
                target = torch.zeros_like(cls_score)
                target[result.pos_inds, gt_labels[result.pos_assigned_gt_inds]] = 1.0
                loss_cls = loss_cls + F.binary_cross_entropy_with_logits(cls_score, target)
                loss_bbox = loss_bbox + F.l1_loss(bbox_pred[result.pos_inds], gt_bboxes[result.pos_assigned_gt_inds])
                results.append(result)
            prefix = "" if lvl == layers - 1 else f"d{lvl}."
            losses[f"{prefix}loss_cls"] = loss_cls / len(results)
            losses[f"{prefix}loss_bbox"] = loss_bbox / len(results)
            sampling_results.append(results)
        return losses, sampling_results


class VisualBlock(nn.Module):
    """A pre-norm transformer block (TOD3Cap: timm's ``Block``)."""

    def __init__(self) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(V_EMBED), nn.LayerNorm(V_EMBED)
        self.attn = nn.MultiheadAttention(V_EMBED, 2, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(V_EMBED, 2 * V_EMBED), nn.GELU(), nn.Linear(2 * V_EMBED, V_EMBED))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class LMLayer(nn.Module):
    """Causal self-attention + MLP; with an adapter prompt, a tanh-gated attention to it (LLaMA-Adapter)."""

    def __init__(self) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(LM_DIM), nn.LayerNorm(LM_DIM)
        self.attn = nn.MultiheadAttention(LM_DIM, 2, batch_first=True)
        self.adapter_attn = nn.MultiheadAttention(LM_DIM, 2, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(LM_DIM, 2 * LM_DIM), nn.GELU(), nn.Linear(2 * LM_DIM, LM_DIM))
        # TOD3Cap's gates start at zero; 0.5 here so the captions depend on the visual rows from step 0
        self.gate = nn.Parameter(torch.full((1,), 0.5))

    def forward(self, h: torch.Tensor, adapter: torch.Tensor | None = None) -> torch.Tensor:
        seq = h.shape[1]
        causal = torch.triu(torch.full((seq, seq), float("-inf")), diagonal=1)
        x = self.norm1(h)
        h = h + self.attn(x, x, x, attn_mask=causal, need_weights=False)[0]
        if adapter is not None:
            h = h + self.gate.tanh() * self.adapter_attn(self.norm1(h), adapter, adapter, need_weights=False)[0]
        return h + self.mlp(self.norm2(h))


class TinyLlama(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.tok_embeddings = nn.Embedding(VOCAB, LM_DIM)
        self.pos_embeddings = nn.Embedding(64, LM_DIM)  # stands in for LLaMA's rotary embedding
        self.layers = nn.ModuleList(LMLayer() for _ in range(LM_LAYERS))
        self.norm = nn.LayerNorm(LM_DIM)
        self.output = nn.Linear(LM_DIM, VOCAB, bias=False)


class LLaMAAdapter(nn.Module):
    """TOD3Cap's ``LLaMA_adapter`` in miniature; ``forward(cap_inputs, det_inputs)`` returns the LM loss."""

    def __init__(self) -> None:
        super().__init__()
        self.downsample = nn.Sequential(
            nn.Conv3d(BEV_DIM, BEV_DIM, kernel_size=1, stride=5, bias=False), nn.BatchNorm3d(BEV_DIM), nn.ReLU())
        self.bev_proj, self.bev_proj_norm = nn.Linear(BEV_DIM, V_EMBED), nn.LayerNorm(V_EMBED)
        self.bbox_query = nn.Linear(CODE, V_EMBED)
        self.visual_blocks = nn.ModuleList(VisualBlock() for _ in range(V_DEPTH))
        self.visual_proj, self.visual_proj_norm = nn.Linear(V_EMBED, LM_DIM), nn.LayerNorm(LM_DIM)
        self.adapter_query = nn.Embedding(QUERY_LEN * QUERY_LAYER, LM_DIM)
        self.llama = TinyLlama()
        self.criterion = nn.CrossEntropyLoss(ignore_index=0)
        for name, param in self.llama.named_parameters():
            param.requires_grad = "gate" in name  # TOD3Cap's "pretrain" phase: the LLaMA is frozen but its gates

    def forward_visual(self, det_inputs: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        feats, pred = det_inputs  # [R, H*W, C] BEV (repeated per row), [R, 10] box codes
        feats = feats.permute(0, 2, 1).reshape(len(feats), BEV_DIM, 1, BEV, BEV)
        feats = self.downsample(feats).flatten(2).permute(0, 2, 1)  # [R, 4, C]
        x = torch.cat([self.bbox_query(pred.unsqueeze(-2)), self.bev_proj_norm(self.bev_proj(feats))], dim=1)
        for block in self.visual_blocks:
            x = block(x)
        return self.visual_proj_norm(self.visual_proj(x[:, :QUERY_LEN]))

    def logits(self, tokens: torch.Tensor, det_inputs: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        visual = self.forward_visual(det_inputs)
        positions = torch.arange(tokens.shape[1], device=tokens.device)
        h = self.llama.tok_embeddings(tokens) + self.llama.pos_embeddings(positions)
        adapter = self.adapter_query.weight.reshape(QUERY_LAYER, QUERY_LEN, -1)
        first_adapted = LM_LAYERS - QUERY_LAYER
        for i, layer in enumerate(self.llama.layers):
            h = layer(h, adapter[i - first_adapted] + visual if i >= first_adapted else None)
        return self.llama.output(self.llama.norm(h))  # [R, T, V]

    def forward(self, cap_inputs: tuple[torch.Tensor, torch.Tensor], det_inputs: tuple[torch.Tensor, torch.Tensor]):
        tokens, labels = cap_inputs
        output = self.logits(tokens, det_inputs)[:, :-1]
        return self.criterion(output.reshape(-1, VOCAB), labels[:, 1:].flatten())


class TinyBEVFormer(nn.Module):
    """``BEVFormer(MVXTwoStageDetector)`` in miniature, with the recipe's lines added (tagged ``# MTA``)."""

    def __init__(self, training_stage: int = 3, mta=None, mta_text_encoder=None, batched_caption: bool = False) -> None:
        super().__init__()
        self.training_stage = training_stage
        self.batched_caption = batched_caption  # test (ii) only: one adapter call on all rows
        self.img_backbone = nn.Conv2d(3, BEV_DIM, kernel_size=3, padding=1)
        self.pts_bbox_head = TinyBEVFormerHead()
        if self.training_stage != 1:
            self.llama_adapter = LLaMAAdapter()
        self.mta_controller = attach_mta(self, mta, text_encoder=mta_text_encoder)  # MTA

    def forward(self, img: torch.Tensor | None = None, return_loss: bool = True, **kwargs: Any) -> Any:
        return self.forward_train(img, **kwargs) if return_loss else self.forward_test(img)

    def forward_train(self, img: torch.Tensor, gt_bboxes: list[torch.Tensor], gt_labels: list[torch.Tensor],
                      gt_captions: list[list[str]]) -> dict[str, torch.Tensor]:
        """Detection + captioning losses of one batch (TOD3Cap tokenises in its dataset; here inline)."""
        img_feats = self.img_backbone(img)
        with torch.no_grad():  # obtain_history_bev: the head runs once more, without grad (MTA ignores it)
            prev_bev = self.pts_bbox_head(img_feats.detach(), only_bev=True)
        encoded = [encode_captions(c) for c in gt_captions]
        return self.forward_pts_train(img_feats, None, gt_bboxes, gt_labels, [t for t, _ in encoded],
                                      [lab for _, lab in encoded], prev_bev, gt_captiontexts_3d=gt_captions)

    def forward_pts_train(self, img_feats, pts_feats, gt_bboxes_3d, gt_labels_3d, gt_captions_3d, gt_caplabels_3d,
                          prev_bev=None, gt_captiontexts_3d=None):
        mta = self.mta_controller if self.training_stage != 1 else None  # MTA
        with mta.step() if mta is not None else nullcontext():  # MTA
            outs = self.pts_bbox_head(img_feats, prev_bev)
            losses, sampling_results = self.pts_bbox_head.loss(gt_bboxes_3d, gt_labels_3d, outs)
            if self.training_stage == 1:
                return losses
            sampling_results = sampling_results[-1]
            caploss, cap_rows = self.caption_head(  # MTA
                outs, pts_feats, sampling_results, gt_captions_3d, gt_caplabels_3d)
            for k in losses.keys():
                losses[k] = losses[k] * 0.3
            losses.update({"loss_cap": caploss * 2})
            if mta is not None:  # MTA
                out = mta.compute(**mta_step_inputs(cap_rows, gt_captiontexts_3d))  # MTA
                losses.update(mta_loss_dict(mta, out))  # MTA
        return losses

    def caption_head(self, outs, pts_feats, sampling_results, gt_captions_3d, gt_caplabels_3d):
        all_bbox_preds, bev_embeds = outs["all_bbox_preds"][-1], outs["bev_embed"]
        loss, batched = [], []
        rows = []  # MTA
        for bs in range(len(sampling_results)):
            sampling_result = sampling_results[bs]
            pos_inds = sampling_result.pos_inds
            sampled_indices = downsample_positives(pos_inds.numel(), K)
            bbox_preds = all_bbox_preds[bs][pos_inds[sampled_indices]]
            bev_embed = bev_embeds[:, bs].unsqueeze(0).repeat(K, 1, 1)
            gt_index = sampling_result.pos_assigned_gt_inds[sampled_indices]
            caption_targets, caplabel_targets = gt_captions_3d[bs][gt_index], gt_caplabels_3d[bs][gt_index]
            rows.append((bs, pos_inds[sampled_indices],  # MTA
                         sampling_result.pos_assigned_gt_inds[sampled_indices], caplabel_targets))  # MTA
            if self.batched_caption:
                batched.append((caption_targets, caplabel_targets, bev_embed, bbox_preds))
                continue
            loss.append(self.llama_adapter((caption_targets, caplabel_targets), (bev_embed, bbox_preds)))
        if self.batched_caption:  # the reference of test (ii): one call, rows padded to the longest caption
            width = max(t.shape[1] for t, _, _, _ in batched)
            tokens = torch.cat([F.pad(t, (0, width - t.shape[1])) for t, _, _, _ in batched])
            labels = torch.cat([F.pad(lab, (0, width - lab.shape[1])) for _, lab, _, _ in batched])
            det = (torch.cat([b for _, _, b, _ in batched]), torch.cat([p for _, _, _, p in batched]))
            loss.append(self.llama_adapter((tokens, labels), det))
        return torch.stack(loss, dim=0).mean(), rows  # MTA

    def forward_test(self, img: torch.Tensor) -> dict[str, torch.Tensor]:
        """Detection outputs and the caption logits of each sample's 2 best queries (the inference graph)."""
        outs = self.pts_bbox_head(self.img_backbone(img))
        cls_scores, bbox_preds = outs["all_cls_scores"][-1], outs["all_bbox_preds"][-1]
        best = cls_scores.sigmoid().amax(-1).topk(2, dim=-1).indices  # [B, 2]
        boxes = torch.cat([bbox_preds[b, best[b]] for b in range(len(best))])
        bev = outs["bev_embed"].transpose(0, 1).repeat_interleave(2, dim=0)
        prompt = torch.tensor(PROMPT).expand(len(boxes), -1)
        return {"cls_scores": cls_scores, "bbox_preds": bbox_preds, "caption_logits": self.llama_adapter.logits(
            prompt, (bev, boxes))}


def downsample_positives(num_pos: int, k: int) -> torch.Tensor:
    """K of ``num_pos`` positives: a random subset, or all of them repeated (then random ones) when fewer."""
    if k <= num_pos:
        return torch.randperm(num_pos)[:k]
    return torch.cat([torch.arange(num_pos).repeat(k // num_pos), torch.randperm(num_pos)[: k % num_pos]])


# ----------------------------------------------------------------------------------------- helpers of the tests
def recipe_config(call_all: bool = True) -> dict[str, Any]:
    """``examples/recipes/tod3cap.yaml`` (TOD3Cap's module paths) with the tiny stack's widths."""
    cfg = yaml.safe_load(RECIPE.read_text())
    cfg.update(text_encoder=None, text_cache_dir=None)
    cfg["bla"]["in_dim"] = V_EMBED
    cfg["dca"].update(caption_dim=VOCAB, dim=8, num_prompts=4)
    if not call_all:
        cfg["bla"]["tap"].pop("call")
        cfg["dca"]["caption_tap"].pop("call")
    return cfg


def build(call_all: bool = True, seed: int = 0, **kwargs: Any) -> TinyBEVFormer:
    torch.manual_seed(seed)
    return TinyBEVFormer(mta=recipe_config(call_all), mta_text_encoder=HashingTextEncoder(dim=12), **kwargs)


CAPTIONS = ["a parked white car", "a walking pedestrian near the curb", "a red bus turning left",
            "The object is ignored", "a traffic cone", "a cyclist riding fast on the road", "a black truck"]


def batch(seed: int, objects: tuple[int, ...] = (6, 2)) -> dict[str, Any]:
    """A batch with ``objects[b]`` GT objects in sample b (fewer than K: TOD3Cap's repeats)."""
    g = torch.Generator().manual_seed(seed)
    return {
        "img": torch.randn(len(objects), 3, 12, 12, generator=g),
        "gt_bboxes": [torch.randn(n, CODE, generator=g) for n in objects],
        "gt_labels": [torch.randint(0, NUM_CLASSES, (n,), generator=g) for n in objects],
        "gt_captions": [[CAPTIONS[int(i)] for i in torch.randint(0, len(CAPTIONS), (n,), generator=g)]
                        for n in objects],
    }


def parse_losses(losses: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
    """mmdet's ``_parse_losses``: the sum of the entries whose key contains ``loss``; every entry logged."""
    log_vars = {k: v.mean() for k, v in losses.items()}
    loss = sum(v for k, v in log_vars.items() if "loss" in k)
    return loss, {k: float(v.detach()) for k, v in log_vars.items()}


def train(model: nn.Module, steps: int, seed: int = 0) -> list[dict[str, float]]:
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)  # built after the model: it holds `model.mta`
    logs = []
    for step in range(steps):
        loss, log_vars = parse_losses(model(**batch(seed + step)))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        logs.append(log_vars)
    return logs


def _code(line: str) -> str:
    return line.split("# MTA")[0].strip()


def _tagged(text: str) -> list[str]:
    """The code of the lines that end with ``# MTA`` (the recipe's added lines)."""
    return [_code(line) for line in text.splitlines() if line.rstrip().endswith("  # MTA")]


# ------------------------------------------------------------------------------------------------------- tests
def test_the_recipe_lines_are_the_lines_the_mmcv_runner_tests_run():
    """Every line the recipe tags `# MTA` is a line of tests/mmcv1's detector or config (mmcv 1.7.2's runner)."""
    doc = DOC.read_text()
    ran = {_code(line) for path in MMCV_RUN for line in path.read_text().splitlines() if "# MTA" in line}
    tagged = _tagged(doc)
    assert len(tagged) >= 15
    assert [t for t in tagged if t not in ran] == []
    for path in ("llama_adapter.visual_blocks.{layer_index}", "llama_adapter.llama.output", "pts_bbox_head"):
        assert path in RECIPE.read_text() and path in doc


def test_the_recipe_yaml_prints_through_mmcv_config():
    """Its strings hold no single quote: mmcv 1.x's Config.pretty_text could not print them (see attach_mta)."""
    from mta_plugin.integrations.mmcv import unprintable_strings

    assert unprintable_strings(yaml.safe_load(RECIPE.read_text())) == []


def test_attach_takes_the_config_dict_of_a_registry_build():
    """mmcv passes `mta=dict(...)` of the model config as a ConfigDict (addict-based; mmengine's is its successor)."""
    config_dict = pytest.importorskip("mmengine.config").ConfigDict
    torch.manual_seed(0)
    model = TinyBEVFormer(mta=config_dict(recipe_config()), mta_text_encoder=HashingTextEncoder(dim=12))
    assert model.mta_controller.taps["bla"].spec.module == "llama_adapter.visual_blocks.3"
    assert model.mta_controller.taps["dca_caption"].spec.call == "all"


def test_train_batch_2_with_call_all_losses_finite_heads_change():
    model = build()
    heads_before = {k: v.clone() for k, v in model.mta.state_dict().items()}
    frozen_before = model.llama_adapter.llama.output.weight.clone()
    logs = train(model, steps=3)
    for log in logs:
        assert {"loss_cls", "loss_bbox", "d0.loss_cls", "loss_cap", "loss_mta", "mta_bla", "mta_dca"} <= set(log)
        assert all(math.isfinite(v) for v in log.values()), log
    moved = [k for k, v in model.mta.state_dict().items() if not torch.equal(v, heads_before[k])]
    assert any(k.startswith("bla.") for k in moved) and any(k.startswith("dca.") for k in moved)
    assert torch.equal(model.llama_adapter.llama.output.weight, frozen_before)  # the LLaMA stays frozen
    # sample 1 has 2 objects for K = 4 rows: 2 repeats left out; "The object is ignored" rows excluded
    assert model.mta_controller.last_output.num_objects <= 2 * K - 2


def test_step_inputs_follow_the_loop_order_repeats_invalid_mask_shifted_and_padded():
    labels_0 = torch.tensor([[0, 0, 7, 8, 2], [0, 0, 9, 2, 0]])  # prompt 0, caption tokens, </s>, padding 0
    labels_1 = torch.tensor([[0, 0, 6, 2], [0, 0, 6, 2], [0, 0, 5, 2]])
    rows = [(0, torch.tensor([11, 4]), torch.tensor([1, 0]), labels_0),
            (1, torch.tensor([3, 3, 8]), torch.tensor([0, 0, 1]), labels_1)]  # sample 1: query 3 repeated
    got = mta_step_inputs(rows, [["car", "bus"], ["cone", "van"]])
    assert got["query_index"].tolist() == [[0, 11], [0, 4], [1, 3], [1, 3], [1, 8]]
    assert got["captions"] == ["bus", "car", "cone", "cone", "van"]
    assert got["valid"].tolist() == [True, True, True, False, True]
    assert got["caption_mask"].tolist() == [  # logits[t] predicts labels[t + 1]; sample 1 padded to width 5
        [False, True, True, True, False], [False, True, True, False, False],
        [False, True, True, False, False], [False, True, True, False, False], [False, True, True, False, False]]


def _mta_loss(batched: bool) -> tuple[torch.Tensor, int]:
    model = build(call_all=not batched, batched_caption=batched)
    model.llama_adapter.downsample.eval()  # BatchNorm's batch statistics differ between K rows and 2K rows
    torch.manual_seed(1)  # the same positives drawn in both arms
    losses = model(**batch(3, objects=(6, 3)))
    return losses["loss_mta"], model.mta_controller.last_output.num_objects


def test_per_sample_loop_with_call_all_equals_one_batched_adapter_call():
    (loop, n_loop), (one, n_one) = _mta_loss(batched=False), _mta_loss(batched=True)
    assert n_loop == n_one > 2
    torch.testing.assert_close(loop, one, rtol=1e-5, atol=1e-6)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, port: int, out: str) -> None:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model = build(seed=rank)  # each rank initialises differently: DDP's broadcast must sync, heads too
            ddp = DistributedDataParallel(model, find_unused_parameters=True, broadcast_buffers=False)
            optimizer = torch.optim.AdamW(ddp.parameters(), lr=1e-3)  # mmcv builds it after the DDP wrap
            start = {k: v.detach().clone() for k, v in model.named_parameters()}
            logs = []
            for step in range(3):
                objects = ((5, 2), (1, 3), (4, 4))[step] if rank == 0 else ((2, 6), (3, 1), (2, 5))[step]
                losses = ddp(**batch(100 * rank + step, objects))
                count = torch.tensor(len(losses))
                dist.all_reduce(count)  # mmdet's _parse_losses asserts this: same keys on every rank
                assert int(count) == 2 * len(losses)
                loss, log_vars = parse_losses(losses)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                logs.append(log_vars)
        state = {k: v.detach().clone() for k, v in model.named_parameters()}
        torch.save({"start": start, "end": state}, Path(out) / f"rank{rank}.pt")
        messages = [str(w.message) for w in caught]
        (Path(out) / f"rank{rank}.json").write_text(json.dumps({"logs": logs, "warnings": messages}))
    finally:
        dist.destroy_process_group()


def test_ddp_gloo_two_processes_find_unused_parameters(tmp_path):
    mp.spawn(_ddp_worker, args=(_free_port(), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    infos = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    for name, value in ranks[0]["end"].items():
        assert torch.equal(value, ranks[1]["end"][name]), name
    heads = [k for k in ranks[0]["end"] if k.startswith("mta.")]
    assert heads and all(not torch.equal(ranks[0]["end"][k], ranks[0]["start"][k]) for k in heads)
    for info in infos:
        assert all(math.isfinite(v) for log in info["logs"] for v in log.values())
        unused = [m for m in info["warnings"] if re.search("unused", m, re.IGNORECASE)]
        assert unused == [] or all("did not find any unused parameters" in m for m in unused), unused


def test_export_inference_state_dict_loads_strict_and_compares_to_bare():
    model = build()
    train(model, steps=1)
    bare = TinyBEVFormer()  # the detector as deployed: no `mta` argument
    bare.load_state_dict(inference_state_dict(model), strict=True)
    with model.mta_controller.detached():
        assert set(model.state_dict()) == set(bare.state_dict())
    assert any(k.startswith("mta.") for k in model.state_dict())  # restored after the block
    report = compare_to_bare(model, bare, (torch.randn(2, 3, 12, 12), False))
    assert report.ok, report.summary
