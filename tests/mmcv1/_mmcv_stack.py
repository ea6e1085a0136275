"""A TOD3Cap-shaped detector as an mmcv 1.x ``BaseModule``, its data, and TOD3Cap's training entry.

Read from jxbbb/TOD3Cap (``tod3cap_camera/``): ``BEVFormer.forward_pts_train`` / ``caption_head``
(``projects/mmdet3d_plugin/bevformer/detectors/bevformer.py``), ``custom_train_detector``
(``.../bevformer/apis/mmdet_train.py``) and ``tools/train.py``; and from mmdet 2.28.2's
``BaseDetector.train_step`` / ``_parse_losses`` (``mmdet/models/detectors/base.py``), written here
because mmdet 2.x does not import without mmcv's compiled ops (``mmdet.models`` imports ``mmcv.ops``).

The lines tagged ``# MTA`` here and in ``tod3cap_stage3_mta.py`` are the recipe's
(``docs/recipes/tod3cap_mmcv.md``); ``tests/recipes/test_tod3cap_recipe.py`` checks that every line the
recipe tags appears verbatim in one of the two files.

Importable by name (``_mmcv_stack``): the DDP test's forked ranks and mmcv's registry find it so.
"""

from __future__ import annotations

import logging
import random
from contextlib import nullcontext  # MTA
from functools import partial
from pathlib import Path
from typing import Any

import mmcv
import numpy as np
import torch
from mmcv.cnn import MODELS as MMCV_MODELS
from mmcv.parallel import DataContainer as DC
from mmcv.parallel import MMDataParallel, MMDistributedDataParallel, collate
from mmcv.runner import BaseModule, build_optimizer, build_runner
from mmcv.utils import Registry, build_from_cfg, get_logger
from torch import nn
from torch.nn import functional as F

from mta_plugin.integrations.mmcv import attach_mta, mta_loss_dict, mta_step_inputs  # MTA

HERE = Path(__file__).resolve().parent
CONFIG = HERE / "tod3cap_stage3_mta.py"

NUM_CLASSES, CODE, NUM_QUERY, DEC_LAYERS = 10, 10, 16, 2  # TOD3Cap: 10 classes, 10-d codes, 900 queries, 6 layers
BEV, BEV_DIM = 10, 16  # a 10 x 10 BEV (TOD3Cap: 50 x 50 x 256); Conv3d stride 5 -> 2 x 2 = 4 BEV tokens
V_EMBED, V_DEPTH, LM_DIM, VOCAB = 24, 8, 16, 40  # TOD3Cap: 768, 8 blocks, 4096, 32,000
QUERY_LEN, QUERY_LAYER, LM_LAYERS, K, WORDS = 2, 2, 3, 4, 12  # TOD3Cap: 10, 31 of 32, 8 positives, 512 tokens
PROMPT = [1, 3, 4]  # <s> + the instruction's tokens (label 0: not supervised)
EOS = 2

LOGGER = get_logger("mmdet", log_level=logging.WARNING)
logging.getLogger("mmcv").setLevel(logging.WARNING)  # init_weights' per-parameter report goes to mmcv's logger
DETECTORS = Registry("models", parent=MMCV_MODELS)  # mmdet 2.x: MODELS = Registry('models', parent=MMCV_MODELS)
DATASETS = Registry("dataset")


# ------------------------------------------------------------------------------------------- the detector
class SamplingResult:
    """What mmdet's sampler gives BEVFormer: matched queries (ascending) and their GT indices."""

    def __init__(self, pos_inds: torch.Tensor, pos_assigned_gt_inds: torch.Tensor) -> None:
        self.pos_inds = pos_inds
        self.pos_assigned_gt_inds = pos_assigned_gt_inds


def greedy_assign(cost: torch.Tensor) -> SamplingResult:
    """One query per GT object by increasing cost (a stand-in for the Hungarian assigner), queries ascending."""
    cost = cost.detach().clone()
    pairs = []
    for _ in range(cost.shape[1]):
        flat = int(cost.argmin())
        query, gt = divmod(flat, cost.shape[1])
        pairs.append((query, gt))
        cost[query, :], cost[:, gt] = float("inf"), float("inf")
    pairs.sort()
    return SamplingResult(torch.tensor([q for q, _ in pairs]), torch.tensor([g for _, g in pairs]))


class TinyBEVFormerHead(BaseModule):
    """BEVFormerHead's interface: ``forward`` -> dict, ``loss`` -> ``(loss_dict, sampling_results)``."""

    def __init__(self, init_cfg: Any = None) -> None:
        super().__init__(init_cfg)
        self.bev_embedding = nn.Parameter(torch.randn(BEV * BEV, BEV_DIM) * 0.1)
        self.query_embedding = nn.Embedding(NUM_QUERY, BEV_DIM)
        self.encoder = nn.Linear(BEV_DIM, BEV_DIM)
        self.decoder = nn.ModuleList(nn.TransformerDecoderLayer(BEV_DIM, 2, 32, dropout=0.1, batch_first=True)
                                     for _ in range(DEC_LAYERS))
        self.cls_branches = nn.ModuleList(nn.Linear(BEV_DIM, NUM_CLASSES) for _ in range(DEC_LAYERS))
        self.reg_branches = nn.ModuleList(nn.Linear(BEV_DIM, CODE) for _ in range(DEC_LAYERS))

    def forward(self, img_feats: torch.Tensor, pts_feats: Any = None, img_metas: Any = None,
                prev_bev: torch.Tensor | None = None, only_bev: bool = False) -> Any:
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

    def loss(self, gt_bboxes_list: list[torch.Tensor], gt_labels_list: list[torch.Tensor], preds_dicts: dict,
             img_metas: Any = None) -> tuple[dict[str, torch.Tensor], list[list[SamplingResult]]]:
        """Per decoder layer and sample: matching (class + L1 box cost), BCE and L1 losses."""
        losses: dict[str, torch.Tensor] = {}
        sampling_results = []
        layers = len(preds_dicts["all_cls_scores"])
        for lvl, (cls_scores, bbox_preds) in enumerate(zip(preds_dicts["all_cls_scores"],
                                                           preds_dicts["all_bbox_preds"])):
            results, loss_cls, loss_bbox = [], 0.0, 0.0
            for cls_score, bbox_pred, gt_bboxes, gt_labels in zip(cls_scores, bbox_preds, gt_bboxes_list,
                                                                  gt_labels_list):
                cost = -cls_score.sigmoid()[:, gt_labels] + torch.cdist(bbox_pred[:, :8], gt_bboxes[:, :8], p=1)
                result = greedy_assign(cost)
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
    """A pre-norm transformer block with dropout (TOD3Cap: timm's ``Block``)."""

    def __init__(self) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(V_EMBED), nn.LayerNorm(V_EMBED)
        self.attn = nn.MultiheadAttention(V_EMBED, 2, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(V_EMBED, 2 * V_EMBED), nn.GELU(), nn.Dropout(0.1),
                                 nn.Linear(2 * V_EMBED, V_EMBED))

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
        self.gate = nn.Parameter(torch.full((1,), 0.5))  # TOD3Cap's gates start at zero

    def forward(self, h: torch.Tensor, adapter: torch.Tensor | None = None) -> torch.Tensor:
        seq = h.shape[1]
        causal = torch.triu(torch.full((seq, seq), float("-inf")), diagonal=1)
        x = self.norm1(h)
        h = h + self.attn(x, x, x, attn_mask=causal, need_weights=False)[0]
        if adapter is not None:
            h = h + self.gate.tanh() * self.adapter_attn(self.norm1(h), adapter, adapter, need_weights=False)[0]
        return h + self.mlp(self.norm2(h))


class TinyLlama(nn.Module):
    """``llama.py``'s ``Transformer`` in miniature: ``tok_embeddings``, ``layers``, ``norm``, ``output``."""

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

    def forward(self, cap_inputs: tuple[torch.Tensor, torch.Tensor], det_inputs: tuple[torch.Tensor, torch.Tensor]):
        tokens, labels = cap_inputs
        feats, pred = det_inputs  # [R, H*W, C] BEV (repeated per row), [R, 10] box codes
        feats = feats.permute(0, 2, 1).reshape(len(feats), BEV_DIM, 1, BEV, BEV)
        feats = self.downsample(feats).flatten(2).permute(0, 2, 1)  # [R, 4, C]
        x = torch.cat([self.bbox_query(pred.unsqueeze(-2)), self.bev_proj_norm(self.bev_proj(feats))], dim=1)
        for block in self.visual_blocks:
            x = block(x)
        visual = self.visual_proj_norm(self.visual_proj(x[:, :QUERY_LEN]))
        h = self.llama.tok_embeddings(tokens) + self.llama.pos_embeddings(torch.arange(tokens.shape[1]))
        adapter = self.adapter_query.weight.reshape(QUERY_LAYER, QUERY_LEN, -1)
        first_adapted = LM_LAYERS - QUERY_LAYER
        for i, layer in enumerate(self.llama.layers):
            h = layer(h, adapter[i - first_adapted] + visual if i >= first_adapted else None)
        output = self.llama.output(self.llama.norm(h))[:, :-1]  # logits[t] predicts labels[t + 1]
        return self.criterion(output.reshape(-1, VOCAB), labels[:, 1:].flatten())


def downsample_positives(num_pos: int, k: int) -> torch.Tensor:
    """TOD3Cap's ``_downsamplecap``: k of the positives, or all of them repeated (then random ones) when fewer."""
    if k <= num_pos:
        return torch.randperm(num_pos)[:k]
    return torch.cat([torch.arange(num_pos).repeat(k // num_pos), torch.randperm(num_pos)[: k % num_pos]])


@DETECTORS.register_module()
class TinyBEVFormer(BaseModule):
    """TOD3Cap's ``BEVFormer`` in miniature, with the recipe's lines (tagged ``# MTA``)."""

    def __init__(self, training_stage: int = 3, init_cfg: Any = None, mta=None, mta_text_encoder=None) -> None:
        super().__init__(init_cfg)
        self.training_stage = training_stage
        self.img_backbone = nn.Conv2d(3, BEV_DIM, kernel_size=3, padding=1)
        self.pts_bbox_head = TinyBEVFormerHead()
        self.llama_adapter = LLaMAAdapter()
        self.mta_controller = attach_mta(self, mta, text_encoder=mta_text_encoder)  # MTA

    # ---- mmdet 2.x's BaseDetector
    def forward(self, return_loss: bool = True, **kwargs: Any) -> Any:
        return self.forward_train(**kwargs) if return_loss else self.forward_test(**kwargs)

    def train_step(self, data: dict, optimizer: Any) -> dict:
        losses = self(**data)
        loss, log_vars = self._parse_losses(losses)
        return dict(loss=loss, log_vars=log_vars, num_samples=len(data["img_metas"]))

    @staticmethod
    def _parse_losses(losses: dict) -> tuple[torch.Tensor, dict]:
        """mmdet 2.x: sum the entries whose key contains ``loss``; all-reduce and log every entry."""
        log_vars = {name: value.mean() for name, value in losses.items()}
        loss = sum(value for key, value in log_vars.items() if "loss" in key)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            length = torch.tensor(len(log_vars), device=loss.device)
            torch.distributed.all_reduce(length)
            assert length == len(log_vars) * torch.distributed.get_world_size(), "loss keys differ across ranks"
        log_vars["loss"] = loss
        for name, value in log_vars.items():
            if torch.distributed.is_available() and torch.distributed.is_initialized():
                value = value.data.clone()
                torch.distributed.all_reduce(value.div_(torch.distributed.get_world_size()))
            log_vars[name] = value.item()
        return loss, log_vars

    # ---- BEVFormer
    def forward_train(self, img_metas, img, gt_bboxes_3d, gt_labels_3d, gt_captions_3d, gt_caplabels_3d,
                      gt_captiontexts_3d=None):
        img_feats = self.img_backbone(img)
        with torch.no_grad():  # obtain_history_bev: the head once more, without grad (MTA ignores it)
            prev_bev = self.pts_bbox_head(img_feats.detach(), None, img_metas, only_bev=True)
        return self.forward_pts_train(img_feats, None, gt_bboxes_3d, gt_labels_3d, gt_captions_3d, gt_caplabels_3d,
                                      img_metas, prev_bev=prev_bev, gt_captiontexts_3d=gt_captiontexts_3d)

    def forward_pts_train(self, img_feats, pts_feats, gt_bboxes_3d, gt_labels_3d, gt_captions_3d,
                          gt_caplabels_3d, img_metas, gt_bboxes_ignore=None, prev_bev=None,
                          gt_captiontexts_3d=None):
        mta = self.mta_controller if self.training_stage != 1 else None  # MTA
        with mta.step() if mta is not None else nullcontext():  # MTA
            outs = self.pts_bbox_head(img_feats, pts_feats, img_metas, prev_bev)
            loss_inputs = [gt_bboxes_3d, gt_labels_3d, outs]
            losses, sampling_results = self.pts_bbox_head.loss(*loss_inputs, img_metas=img_metas)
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
        loss = []
        rows = []  # MTA
        for bs in range(len(sampling_results)):
            sampling_result = sampling_results[bs]
            pos_inds = sampling_result.pos_inds
            sampled_indices = downsample_positives(pos_inds.numel(), K)
            bbox_preds = all_bbox_preds[bs][pos_inds[sampled_indices]]
            bev_embed = bev_embeds[:, bs].unsqueeze(0).repeat(K, 1, 1)
            caption_targets = gt_captions_3d[bs][sampling_result.pos_assigned_gt_inds[sampled_indices]]
            caplabel_targets = gt_caplabels_3d[bs][sampling_result.pos_assigned_gt_inds[sampled_indices]]
            rows.append((bs, pos_inds[sampled_indices],  # MTA
                         sampling_result.pos_assigned_gt_inds[sampled_indices], caplabel_targets))  # MTA
            loss.append(self.llama_adapter((caption_targets, caplabel_targets), (bev_embed, bbox_preds)))
        return torch.stack(loss, dim=0).mean(), rows  # MTA

    def forward_test(self, img_metas, img, **kwargs: Any) -> dict[str, torch.Tensor]:
        outs = self.pts_bbox_head(self.img_backbone(img), None, img_metas)
        return {"cls_scores": outs["all_cls_scores"][-1], "bbox_preds": outs["all_bbox_preds"][-1]}


# ------------------------------------------------------------------------------------------------- the data
CAPTIONS = ["a parked white car", "a walking pedestrian near the curb", "a red bus turning left",
            "The object is ignored", "a traffic cone", "a cyclist riding fast", "a black truck"]


def tokenize(caption: str) -> list[int]:
    """``<s>`` + prompt + the caption's words (hashed into the vocabulary) + ``</s>``."""
    return PROMPT + [5 + sum(map(ord, w)) % (VOCAB - 5) for w in caption.lower().split()] + [EOS]


@DATASETS.register_module()
class TinyCaptionDataset(torch.utils.data.Dataset):
    """Samples as TOD3Cap's pipeline leaves them: ``DataContainer`` fields, captions tokenised and padded with 0.

    ``gt_captiontexts_3d`` (the strings, for BLA) is the recipe's added field: ``DC(answers, cpu_only=True)``.
    """

    def __init__(self, size: int = 8, objects: tuple[int, ...] = (6, 2, 5, 3), seed: int = 1234) -> None:
        g = torch.Generator().manual_seed(seed)
        self.items = []
        for i in range(size):
            n = objects[i % len(objects)]
            answers = [CAPTIONS[int(j)] for j in torch.randint(0, len(CAPTIONS), (n,), generator=g)]
            tokens = torch.zeros(n, WORDS, dtype=torch.long)
            for row, caption in enumerate(answers):
                ids = tokenize(caption)[:WORDS]
                tokens[row, : len(ids)] = torch.tensor(ids)
            labels = tokens.clone()
            labels[:, : len(PROMPT)] = 0
            self.items.append(dict(
                img_metas=DC({"sample_idx": i}, cpu_only=True),
                img=DC(torch.randn(3, 12, 12, generator=g), stack=True),
                gt_bboxes_3d=DC(torch.randn(n, CODE, generator=g)),
                gt_labels_3d=DC(torch.randint(0, NUM_CLASSES, (n,), generator=g)),
                gt_captions_3d=DC(tokens),
                gt_caplabels_3d=DC(labels),
                gt_captiontexts_3d=DC(answers, cpu_only=True),
            ))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        return self.items[index]


# ------------------------------------------------------------------------------------- TOD3Cap's training entry
class CPUDistributedDataParallel(MMDistributedDataParallel):
    """MMDDP that scatters to the CPU first: without ``device_ids`` mmcv's ``train_step`` does not scatter.

    On GPUs (``device_ids=[torch.cuda.current_device()]``, as TOD3Cap passes) mmcv scatters by itself and
    this class is not needed; on a CPU the model would otherwise receive ``DataContainer``s.
    """

    def train_step(self, *inputs: Any, **kwargs: Any) -> Any:
        inputs, kwargs = self.scatter(inputs, kwargs, [-1])
        return super().train_step(*inputs[0], **kwargs[0])


def set_random_seed(seed: int) -> None:
    """mmdet's ``set_random_seed`` on the CPU."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def build_detector(model_cfg: dict, seed: int = 0, text_encoder: Any = None) -> TinyBEVFormer:
    """tools/train.py: seed, ``build_model(cfg.model)``, then ``model.init_weights()``."""
    set_random_seed(seed)
    cfg = dict(model_cfg) if text_encoder is None else dict(model_cfg, mta_text_encoder=text_encoder)
    model = DETECTORS.build(cfg)
    model.init_weights()
    return model


def load_config(**overrides: Any) -> mmcv.Config:
    """The stage-3 config file with ``overrides`` merged (``Config.merge_from_dict`` keys such as ``runner.type``)."""
    cfg = mmcv.Config.fromfile(str(CONFIG))
    cfg.merge_from_dict(overrides)
    return cfg


def train_detector(model: nn.Module, cfg: mmcv.Config, distributed: bool = False, resume_from: str | None = None,
                   optimizer_config: Any = None) -> Any:
    """TOD3Cap's ``custom_train_detector`` on the CPU: wrap, ``build_optimizer``, ``build_runner``, hooks, run.

    Returns the runner after ``run`` (its ``model`` the wrapped detector).
    """
    dataset = build_from_cfg(cfg.data.train, DATASETS)
    sampler = None
    if distributed:
        sampler = torch.utils.data.distributed.DistributedSampler(dataset, shuffle=False)
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.data.samples_per_gpu, sampler=sampler,
                                         shuffle=False, num_workers=0,
                                         collate_fn=partial(collate, samples_per_gpu=cfg.data.samples_per_gpu))
    if distributed:
        wrapped = CPUDistributedDataParallel(model, broadcast_buffers=False,
                                             find_unused_parameters=cfg.get("find_unused_parameters", False))
    else:
        wrapped = MMDataParallel(model)  # TOD3Cap: MMDataParallel(model.cuda(cfg.gpu_ids[0]), device_ids=cfg.gpu_ids)
    optimizer = build_optimizer(wrapped, cfg.optimizer)
    mmcv.mkdir_or_exist(cfg.work_dir)
    runner = build_runner(cfg.runner, default_args=dict(model=wrapped, optimizer=optimizer, work_dir=cfg.work_dir,
                                                        logger=LOGGER, meta=dict(config=cfg.pretty_text, seed=0)))
    runner.timestamp = "log"
    if optimizer_config is None:
        optimizer_config = cfg.optimizer_config  # TOD3Cap: OptimizerHook(**cfg.optimizer_config) if no `type`
    runner.register_training_hooks(cfg.lr_config, optimizer_config, cfg.checkpoint_config, cfg.log_config,
                                   cfg.get("momentum_config", None))
    if resume_from:
        runner.resume(resume_from)
    runner.run([loader], cfg.workflow)
    return runner


def ddp_worker(rank: int, world_size: int, port: int, work_dir: str, resume_from: str | None) -> None:
    """One rank of a gloo run of TOD3Cap's entry with MMDistributedDataParallel(find_unused_parameters=True)."""
    torch.set_num_threads(1)
    torch.distributed.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                                         world_size=world_size)
    try:
        cfg = load_config(work_dir=work_dir)
        detector = build_detector(cfg.model, seed=rank)  # each rank initialises differently: DDP broadcasts rank 0's
        start = {k: v.detach().clone() for k, v in detector.named_parameters()}
        runner = train_detector(detector, cfg, distributed=True, resume_from=resume_from)
        torch.save({"start": start, "end": {k: v.detach().clone() for k, v in detector.named_parameters()},
                    "buffers": {k: v.detach().clone() for k, v in detector.named_buffers()},
                    "wrapper": type(runner.model).__name__, "log": dict(runner.log_buffer.output)},
                   Path(work_dir) / f"rank{rank}.pt")
    finally:
        torch.distributed.destroy_process_group()
