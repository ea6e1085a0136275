"""Helpers for the scale tests: a tiny toy stack, its LightningModule and data, and reference-stack data.

A uniquely named module (not conftest) so that no test imports another folder's conftest, and so that
spawned DDP workers can import it by name.

* :class:`ToyStack` — detector + captioner in a few hundred parameters; the Q-Former blocks can run
  under activation checkpointing (``checkpointing`` = ``None`` | ``"reentrant"`` | ``"non_reentrant"``).
* :class:`ToyLit` — the toy stack as a LightningModule with :class:`~mta_plugin.lightning.MTAMixin`;
  every input comes from the dataloader (nothing derived from ``global_step``).
* :class:`ToyScenes` / :func:`collate_toy` — deterministic toy samples with 0..3 captioned objects.
* :class:`ResumableLoader` — a loader with ``state_dict`` / ``load_state_dict`` (Lightning then
  resumes mid-epoch at the right batch).
* :func:`reference_scene` / :class:`ReferenceScenes` — samples in the data contract of
  :func:`mta_plugin.data.collate_caption_batch` for the TOD3Cap-shaped reference stack.
"""

from __future__ import annotations

import math
import os
import socket
from collections.abc import Sequence
from typing import Any

import lightning.pytorch as pl
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from mta_plugin import MTAMixin
from mta_plugin.boxes import DETECTION_CLASSES

NUM_CLASSES, BOX_DIM, VOCAB, QUERIES, DIM, FEAT = 10, 10, 24, 6, 16, 8
ROWS_PER_SAMPLE, TOKENS = 2, 4
WORDS = ("car", "bus", "truck", "cone", "barrier", "parked", "moving", "left", "right", "near", "far")


# ----------------------------------------------------------------------------------------- toy stack
class ToyDetHead(nn.Module):
    """Two decoder layers; returns BEVFormer's dict (``all_cls_scores`` / ``all_bbox_preds`` ``[L, B, Q, ·]``)."""

    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(DIM, DIM) for _ in range(2))
        self.cls_branches = nn.ModuleList(nn.Linear(DIM, NUM_CLASSES) for _ in range(2))
        self.reg_branches = nn.ModuleList(nn.Linear(DIM, BOX_DIM) for _ in range(2))

    def forward(self, feats: torch.Tensor) -> dict[str, torch.Tensor]:
        cls, reg, h = [], [], feats
        for layer, c, r in zip(self.layers, self.cls_branches, self.reg_branches):
            h = torch.tanh(layer(h))
            cls.append(c(h))
            reg.append(r(h))
        return {"all_cls_scores": torch.stack(cls), "all_bbox_preds": torch.stack(reg)}


class ToyBlock(nn.Module):
    """A residual MLP block over tokens ``[M, K, D]`` (stands in for a Q-Former block)."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(DIM, DIM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + torch.tanh(self.lin(x))


class ToyLM(nn.Module):
    """Prefix + token embeddings → causal running mean → vocabulary logits; returns ``(logits, hidden)``."""

    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Embedding(VOCAB, DIM)
        self.out = nn.Linear(DIM, VOCAB)

    def forward(self, prefix: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = torch.cat([prefix, self.embed(tokens)], dim=1)
        h = torch.cumsum(h, dim=1) / torch.arange(1, h.shape[1] + 1, device=h.device, dtype=h.dtype)[None, :, None]
        return self.out(h), h


class ToyCaptionHead(nn.Module):
    def __init__(self, blocks: int = 3, checkpointing: str | None = None) -> None:
        super().__init__()
        self.box_proj = nn.Linear(BOX_DIM, DIM)
        self.bev_proj = nn.Linear(DIM, DIM)
        self.visual_blocks = nn.ModuleList(ToyBlock() for _ in range(blocks))
        self.llm = ToyLM()
        self.checkpointing = checkpointing

    def forward(self, bev: torch.Tensor, boxes: torch.Tensor, tokens: torch.Tensor):
        x = torch.cat([self.box_proj(boxes)[:, None], self.bev_proj(bev)], dim=1)
        for block in self.visual_blocks:
            if self.checkpointing is None:
                x = block(x)
            else:
                x = checkpoint(block, x, use_reentrant=self.checkpointing == "reentrant")
        return self.llm(x[:, :1], tokens)


class ToyStack(nn.Module):
    """``forward(x)`` is the inference graph (detection only); ``forward_train`` runs both branches once."""

    def __init__(self, checkpointing: str | None = None) -> None:
        super().__init__()
        self.backbone = nn.Linear(FEAT, DIM)
        self.det_head = ToyDetHead()
        self.caption_head = ToyCaptionHead(checkpointing=checkpointing)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.det_head(torch.relu(self.backbone(x)))

    def forward_train(self, x: torch.Tensor, query_index: torch.Tensor, tokens: torch.Tensor):
        feats = torch.relu(self.backbone(x))
        out = self.det_head(feats)
        boxes = out["all_bbox_preds"][-1][query_index[:, 0], query_index[:, 1]]
        logits, _ = self.caption_head(feats[query_index[:, 0]], boxes, tokens)
        return out, logits


def toy_mta_config(prefix: str = "stack.", **overrides: Any) -> dict[str, Any]:
    """An MTA config for :class:`ToyStack` (paths relative to a module holding it at ``prefix``).

    ``overrides`` are ``section__key=value`` (``dca__gather_distributed=True``) or top-level keys.
    """
    cfg: dict[str, Any] = {
        "bla": {"tap": {"module": prefix + "caption_head.visual_blocks.{layer_index}", "select": "[:, 0]"},
                # init default: these tests check where BLA's gradient reaches on the first step, which the
                # default zero last layer of Φ^Q sends nowhere (by design)
                "layer": 2, "in_dim": DIM, "init": "default"},
        "dca": {"cls_tap": prefix + "det_head|['all_cls_scores'][-1]",
                "box_tap": prefix + "det_head|['all_bbox_preds'][-1]",
                "caption_tap": prefix + "caption_head.llm|[0]",
                "num_classes": NUM_CLASSES, "box_dim": BOX_DIM, "caption_dim": VOCAB, "dim": 8, "num_prompts": 4,
                "caption_projection": "low_rank"},  # the toy LM has no output embedding to find
    }
    for key, value in overrides.items():
        section, _, name = key.partition("__")
        if name:
            cfg[section][name] = value
        else:
            cfg[section] = value
    return cfg


def toy_losses(stack: ToyStack, batch: dict[str, Any]):
    """``(base_loss, det_out, logits)``: the toy stack's own loss (det + LM on valid rows)."""
    out, logits = stack.forward_train(batch["x"], batch["query_index"], batch["tokens"])
    det = out["all_cls_scores"][-1].pow(2).mean() + 0.1 * out["all_bbox_preds"][-1].pow(2).mean()
    rows = batch["valid"]
    text_logits = logits[:, :-1]  # position t predicts token t (position 0 is the prefix)
    if bool(rows.any()):
        lm = F.cross_entropy(text_logits[rows].reshape(-1, VOCAB), batch["tokens"][rows].reshape(-1))
    else:
        lm = logits.sum() * 0.0
    return det + lm, out, logits


class ToyLit(MTAMixin, pl.LightningModule):
    """The toy stack with MTA; records each step's losses in ``history``.

    Args:
        lr: learning rate.
        optimizer: ``"sgd"`` (plain, no momentum: an update is exactly ``-lr * grad``) or ``"adamw"``.
        checkpointing: activation checkpointing of the Q-Former blocks (see :class:`ToyStack`).
        seed: seeds the weights.
    """

    def __init__(self, lr: float = 0.05, optimizer: str = "sgd", checkpointing: str | None = None,
                 seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.stack = ToyStack(checkpointing)
        self.lr, self.optimizer_name = lr, optimizer
        self.history: list[dict[str, float]] = []

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.stack(x)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        base, _, _ = toy_losses(self.stack, batch)
        size = int(batch["x"].shape[0])
        mta = self.mta_loss(captions=batch["captions"], query_index=batch["query_index"],
                            caption_mask=batch["caption_mask"], valid=batch["valid"], batch_size=size)
        self.history.append({"step": float(self.global_step), "base": float(base), "mta": float(mta)})
        return base + mta

    def configure_optimizers(self) -> torch.optim.Optimizer:
        groups = self.mta_optimizer_param_groups(lr=self.lr)
        if self.optimizer_name == "adamw":
            return torch.optim.AdamW(groups, lr=self.lr, weight_decay=0.01)
        return torch.optim.SGD(groups, lr=self.lr)


# --------------------------------------------------------------------------------------- toy data
def toy_sample(index: int, seed: int = 0, objects: int | None = None) -> dict[str, Any]:
    """One deterministic toy sample: query features and 0..3 captioned objects (``objects`` forces a count)."""
    g = torch.Generator().manual_seed(seed * 100_003 + index)
    n = int(torch.randint(0, 4, (1,), generator=g)) if objects is None else objects
    words = [" ".join(WORDS[int(i)] for i in torch.randint(len(WORDS), (3,), generator=g)) for _ in range(n)]
    return {
        "x": torch.randn(QUERIES, FEAT, generator=g),
        "queries": torch.randperm(QUERIES, generator=g)[:n],
        "tokens": torch.randint(0, VOCAB, (n, TOKENS), generator=g),
        "captions": words,
    }


class ToyScenes(torch.utils.data.Dataset):
    """``length`` toy samples; ``empty`` lists indices forced to have no captioned object."""

    def __init__(self, length: int = 16, seed: int = 0, empty: Sequence[int] = ()) -> None:
        self.length, self.seed, self.empty = length, seed, set(empty)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Any]:
        return toy_sample(index, self.seed, 0 if index in self.empty else None)


def collate_toy(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """``ROWS_PER_SAMPLE`` caption rows per sample (extra objects dropped, missing ones padded, ``valid=False``)."""
    qi, tokens, captions, valid = [], [], [], []
    for b, item in enumerate(items):
        n = len(item["captions"])
        for r in range(ROWS_PER_SAMPLE):
            real = r < n
            qi.append([b, int(item["queries"][r]) if real else 0])
            tokens.append(item["tokens"][r] if real else torch.zeros(TOKENS, dtype=torch.long))
            captions.append(item["captions"][r] if real else "")
            valid.append(real)
    rows = len(valid)
    mask = torch.zeros(rows, TOKENS + 1, dtype=torch.bool)
    mask[:, :TOKENS] = torch.tensor(valid)[:, None]
    return {
        "x": torch.stack([it["x"] for it in items]),
        "query_index": torch.tensor(qi, dtype=torch.long),
        "tokens": torch.stack(tokens),
        "captions": captions,
        "caption_mask": mask,
        "valid": torch.tensor(valid),
    }


class ResumableLoader:
    """Shuffled batches of a dataset, reshuffled per epoch from ``seed``, that can resume mid-epoch.

    Lightning saves ``state_dict()`` in checkpoints for loaders that have it and hands it back through
    ``load_state_dict`` before iterating again, so a resumed epoch starts at the first batch not trained
    on (a plain ``DataLoader`` would restart the epoch from its first batch).
    """

    def __init__(self, dataset: torch.utils.data.Dataset, batch_size: int = 2, seed: int = 0) -> None:
        self.dataset, self.batch_size, self.seed = dataset, batch_size, seed
        self.epoch, self.trained, self._resume_at = -1, 0, 0

    def __len__(self) -> int:
        return math.ceil(len(self.dataset) / self.batch_size)

    def __iter__(self):
        if self._resume_at:
            start, self._resume_at = self._resume_at, 0
        else:
            self.epoch, start = self.epoch + 1, 0
        self.trained = start  # batches of this epoch handed out
        order = torch.randperm(len(self.dataset), generator=torch.Generator().manual_seed(self.seed + self.epoch))
        for b in range(start, len(self)):
            ids = order[b * self.batch_size : (b + 1) * self.batch_size].tolist()
            self.trained += 1
            yield collate_toy([self.dataset[i] for i in ids])

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "trained": self.trained}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch, self._resume_at = int(state["epoch"]), int(state["trained"])


# ------------------------------------------------------------------------------- reference stack data
CAMERA_YAWS = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)
COLOURS = ("black", "white", "red", "blue")


def camera_rig(height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics ``[6, 3, 3]`` and cam2ego ``[6, 4, 4]`` of a ring of six 70°-wide cameras."""
    intrinsics, cam2ego = [], []
    for yaw_deg in CAMERA_YAWS:
        f = (width / 2) / math.tan(math.radians(70.0) / 2)
        intrinsics.append(torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]))
        yaw = math.radians(yaw_deg)
        pose = torch.eye(4)
        pose[:3, :3] = torch.stack([torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0]), torch.tensor([0.0, 0.0, -1.0]),
                                    torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])], dim=1)
        pose[:3, 3] = torch.tensor([math.cos(yaw), math.sin(yaw), 1.6])
        cam2ego.append(pose)
    return torch.stack(intrinsics), torch.stack(cam2ego)


def reference_scene(index: int, objects: int, seed: int = 0, hw: tuple[int, int] = (36, 64)) -> dict[str, Any]:
    """One dataset item in the reference data contract with ``objects`` captioned GT boxes."""
    g = torch.Generator().manual_seed(seed * 7919 + index)
    intrinsics, cam2ego = camera_rig(*hw)
    xy = (torch.rand(objects, 2, generator=g) - 0.5) * 40.0
    size = torch.rand(objects, 3, generator=g) * 2.0 + 1.0
    yaw = (torch.rand(objects, 1, generator=g) - 0.5) * 2 * math.pi
    boxes = torch.cat([xy, torch.rand(objects, 1, generator=g), size, yaw, torch.zeros(objects, 2)], dim=1)
    labels = torch.randint(len(DETECTION_CLASSES), (objects,), generator=g)
    captions = [
        f"a {COLOURS[int(torch.randint(len(COLOURS), (1,), generator=g))]}"
        f" {DETECTION_CLASSES[int(c)].replace('_', ' ')} is {'left' if float(b[1]) > 0 else 'right'} of the ego car ."
        for c, b in zip(labels, boxes)
    ]
    return {
        "images": torch.rand(6, 3, *hw, generator=g),
        "intrinsics": intrinsics,
        "cam2ego": cam2ego,
        "gt_boxes": boxes.float(),
        "gt_labels": labels,
        "gt_attributes": torch.full((objects,), -1, dtype=torch.long),
        "gt_num_pts": torch.ones(objects, dtype=torch.long),
        "gt_captions": captions,
        "ann_tokens": [f"ann-{index}-{j}" for j in range(objects)],
        "sample_token": f"sample-{seed}-{index}",
        "scene_meta": {"scene_token": f"scene-{index // 2}", "scene_name": f"scene-{index // 2}", "description": "",
                       "weather": "sunny", "time_of_day": "day"},
    }


class ReferenceScenes(torch.utils.data.Dataset):
    """Reference-contract samples; ``objects[i]`` is the number of captioned objects of sample ``i``."""

    def __init__(self, objects: Sequence[int], seed: int = 0) -> None:
        self.objects, self.seed = list(objects), seed

    def __len__(self) -> int:
        return len(self.objects)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return reference_scene(index, self.objects[index], self.seed)

    def captions(self) -> list[str]:
        return [c for i in range(len(self)) for c in self[i]["gt_captions"]]


REFERENCE_TINY = dict(
    preset="demo", embed_dims=32, num_queries=20, bev_h=10, bev_w=10, backbone_channels=[8, 16], ffn_dims=64,
    qformer_dim=64, qformer_depth=2, bev_token_stride=5, num_visual_tokens=2, llm_hidden_size=64,
    llm_intermediate_size=128, llm_layers=1, adapter_layers=1, captions_per_sample=2, num_predictions=5,
    caption_sampling="first",
)
"""A very small reference stack (two Q-Former blocks, one LLM layer) for the DDP and hostile-input tests."""


def reference_mta_config(**dca: Any) -> dict[str, Any]:
    """The packaged default ``mta`` config adapted to :data:`REFERENCE_TINY` (ℓ = 1 of 2 blocks, hashing text)."""
    from importlib.resources import files

    import yaml

    cfg = yaml.safe_load((files("mta_plugin.conf") / "mta" / "default.yaml").read_text())
    cfg["text_cache_dir"] = None
    cfg["text_encoder"] = {"kind": "hashing", "dim": 32}
    cfg["bla"]["layer"] = 1
    cfg["dca"].update({"dim": 16, "num_prompts": 4, **dca})
    return cfg


class RankSlice(torch.utils.data.Sampler):
    """Indices ``rank, rank + world, ...`` with rank and world read when iterated (inside the worker).

    Used with ``Trainer(use_distributed_sampler=False)`` so a test knows exactly which sample each rank
    sees at each step (Lightning's own DistributedSampler shuffles training data).
    """

    def __init__(self, length: int) -> None:
        self.length = length

    def _rank_world(self) -> tuple[int, int]:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return dist.get_rank(), dist.get_world_size()
        return 0, 1

    def __iter__(self):
        rank, world = self._rank_world()
        return iter(range(rank, self.length, world))

    def __len__(self) -> int:
        rank, world = self._rank_world()
        return len(range(rank, self.length, world))


# ------------------------------------------------------------------------------------- processes
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_bytes() -> int:
    """Resident set size of this process (Linux ``/proc/self/statm``)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def forward_hook_count(model: nn.Module) -> int:
    return sum(len(m._forward_hooks) for m in model.modules())
