"""A tiny mmengine detector + captioner, its data and its MTA targets, for the mmengine integration tests.

Importable by name (``_mmengine_stack``) so that the runner's config can name the targets
function by import path and the DDP test's spawned processes can find the worker.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from mmengine.model import BaseModel
from mmengine.registry import DATASETS, MODELS, Registry
from torch import nn
from torch.nn import functional as F

import mta_plugin.integrations.mmengine  # noqa: F401  (registers MTAModel and MTACheckpointHook)

IN, DIM, QUERIES, CLASSES, BOX, VOCAB, OBJECTS, TOKENS, BLOCKS = 6, 8, 5, 4, 3, 11, 2, 3, 3
CAPTIONS = ("a parked car", "a walking pedestrian", "a traffic cone", "a moving bus")


class Block(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(DIM, DIM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + torch.tanh(self.lin(x))


class TinyLM(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Embedding(VOCAB, DIM)
        self.head = nn.Linear(DIM, VOCAB)

    def forward(self, prefix: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        h = torch.cat([prefix, self.embed(tokens)], dim=1)
        h = torch.cumsum(h, dim=1) / torch.arange(1, h.shape[1] + 1)[None, :, None]
        return self.head(h)  # [M, 1 + T, V]: position t predicts token t


@MODELS.register_module(name="MTATinyStack", force=True)
class TinyStack(BaseModel):
    """Detector (queries → class scores, boxes) + captioner (box token → Q-Former blocks → LM) of matched queries."""

    def __init__(self, data_preprocessor: Any = None, init_cfg: Any = None) -> None:
        super().__init__(data_preprocessor=data_preprocessor, init_cfg=init_cfg)
        self.encoder = nn.Linear(IN, DIM)
        self.cls_head = nn.Linear(DIM, CLASSES)
        self.box_head = nn.Linear(DIM, BOX)
        self.box_token = nn.Linear(BOX, DIM)
        self.qformer = nn.ModuleList(Block() for _ in range(BLOCKS))
        self.lm = TinyLM()

    def detect(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = torch.tanh(self.encoder(inputs))
        return h, self.cls_head(h), self.box_head(h)

    def forward(self, inputs: torch.Tensor, data_samples: Any = None, mode: str = "tensor") -> Any:
        h, cls, box = self.detect(inputs)
        if mode == "tensor":
            return cls, box
        if mode == "predict":
            return [{"scores": c.sigmoid(), "boxes": b} for c, b in zip(cls, box)]
        b, q = query_index(data_samples).unbind(1)
        labels = data_samples["labels"].reshape(-1)
        loss_det = F.cross_entropy(cls[b, q], labels) + F.mse_loss(box[b, q], data_samples["boxes"].reshape(-1, BOX))
        x = torch.stack([self.box_token(box[b, q]), h[b, q]], dim=1)  # [M, 2, D]: object token first
        for block in self.qformer:
            x = block(x)
        tokens = data_samples["tokens"].reshape(-1, TOKENS)
        logits = self.lm(x[:, :1], tokens)
        loss_lm = F.cross_entropy(logits[:, :-1].reshape(-1, VOCAB), tokens.reshape(-1))
        return {"loss_det": loss_det, "loss_lm": loss_lm}


@MODELS.register_module(name="MTATinyDropoutStack", force=True)
class TinyDropoutStack(TinyStack):
    """TinyStack with dropout on the query features: every training step draws from the torch stream."""

    def detect(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = F.dropout(torch.tanh(self.encoder(inputs)), p=0.3, training=self.training)
        return h, self.cls_head(h), self.box_head(h)


# a downstream project's registry, as mmdet3d's: a child of mmengine's MODELS with its own scope
SCOPED_MODELS = Registry("model", parent=MODELS, scope="mta_test_scope")
SCOPED_MODELS.register_module(name="ScopedTinyStack", module=TinyStack, force=True)


def query_index(data_samples: dict) -> torch.Tensor:
    """[B·M, 2] (batch, query) of the captioned objects, batch-major."""
    queries = data_samples["queries"]
    batch = torch.arange(queries.shape[0])[:, None].expand_as(queries)
    return torch.stack([batch.reshape(-1), queries.reshape(-1)], dim=1)


def tiny_targets(model: nn.Module, inputs: Any, data_samples: dict, losses: dict) -> dict:
    """The `targets` contract: MTA.compute's arguments for this step's captioned objects."""
    ids = data_samples["caption_ids"].reshape(-1)
    rows = ids.shape[0]
    mask = torch.zeros(rows, TOKENS + 1, dtype=torch.bool)
    mask[:, :TOKENS] = True  # logits positions 0..T-1 predict the caption's T tokens
    return {"captions": [CAPTIONS[i] for i in ids.tolist()], "query_index": query_index(data_samples),
            "caption_mask": mask}


@DATASETS.register_module(name="MTATinyDataset", force=True)
class TinyDataset(torch.utils.data.Dataset):
    """Deterministic samples: query features, captioned queries, their labels, boxes, caption ids and tokens."""

    def __init__(self, size: int = 8) -> None:
        g = torch.Generator().manual_seed(1234)
        self.items = []
        for _ in range(size):
            ids = torch.randint(0, len(CAPTIONS), (OBJECTS,), generator=g)
            self.items.append({
                "inputs": torch.randn(QUERIES, IN, generator=g),
                "data_samples": {
                    "queries": torch.randperm(QUERIES, generator=g)[:OBJECTS],
                    "labels": ids % CLASSES,
                    "boxes": torch.randn(OBJECTS, BOX, generator=g),
                    "caption_ids": ids,
                    "tokens": (ids[:, None] * 2 + torch.arange(TOKENS)) % VOCAB,
                },
            })
        self.metainfo = {"name": "tiny"}

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        return self.items[index]


def mta_config(**overrides: Any) -> dict:
    cfg = {
        "bla": {"tap": {"module": "qformer.{layer_index}", "select": "[:, 0]"}, "layer": 2, "in_dim": DIM},
        "dca": {"cls_tap": "cls_head", "box_tap": "box_head", "caption_tap": "lm", "num_classes": CLASSES,
                "box_dim": BOX, "caption_dim": VOCAB, "dim": 8, "num_prompts": 4},
    }
    cfg.update(overrides)
    return cfg


def wrapper_config(mta: dict | None = None, model: dict | None = None) -> dict:
    return {
        "type": "MTAModel",
        "model": model if model is not None else {"type": "MTATinyStack"},
        "mta": mta if mta is not None else mta_config(),
        "targets": "tests.integrations._mmengine_stack:tiny_targets",
        "text_encoder": {"kind": "hashing", "dim": 12},
    }


def runner_config(work_dir: Path, model: dict, max_iters: int = 4, name: str = "run", **extra: Any) -> dict:
    """What every test Runner shares: tiny data in a fixed order, AdamW, CPU, quiet logs."""
    cfg = {
        "model": model,
        "work_dir": str(work_dir),
        "experiment_name": name,
        "train_dataloader": {"dataset": {"type": "MTATinyDataset"},
                             "sampler": {"type": "DefaultSampler", "shuffle": False}, "batch_size": 2,
                             "num_workers": 0, "collate_fn": {"type": "default_collate"}},
        "train_cfg": {"by_epoch": False, "max_iters": max_iters},
        "optim_wrapper": {"optimizer": {"type": "AdamW", "lr": 1e-2}},
        "default_hooks": {"logger": {"type": "LoggerHook", "interval": 1},
                          "checkpoint": {"type": "CheckpointHook", "interval": 2, "by_epoch": False}},
        "randomness": {"seed": 0},
        "env_cfg": {"dist_cfg": {"backend": "gloo"}},
        "log_level": "WARNING",
    }
    cfg.update(extra)
    return cfg


def ddp_worker(rank: int, world_size: int, port: int, work_dir: str) -> None:
    """One rank of the gloo DDP run: mmengine's Runner with launcher='pytorch' on the CPU."""
    from mmengine.config import Config
    from mmengine.runner import Runner

    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world_size),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    # mmengine's init_dist calls torch.cuda.set_device(local_rank), which a CPU-only torch build lacks
    # (AttributeError: torch._C._cuda_setDevice); the runner skips init_dist when the group exists.
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world_size)
    try:
        cfg = runner_config(Path(work_dir), wrapper_config(), max_iters=2, name="ddp", launcher="pytorch",
                            # the runner's default DDP wrapper passes device_ids=[LOCAL_RANK]: GPU only
                            model_wrapper_cfg={"type": "MMDistributedDataParallel", "device_ids": None})
        cfg["default_hooks"] = {"checkpoint": None}
        runner = Runner.from_cfg(Config(cfg))  # `model_wrapper_cfg` is read from the config only
        runner.train()
        model = runner.model.module
        scalars = {k: float(v.current()) for k, v in runner.message_hub.log_scalars.items()}
        torch.save({"state": {k: v.detach().clone() for k, v in model.state_dict().items()
                              if isinstance(v, torch.Tensor)},
                    "wrapper": type(runner.model).__name__, "scalars": scalars},
                   Path(work_dir) / f"rank{rank}.pt")
    finally:
        torch.distributed.destroy_process_group()
