"""MTA in a Lightning Fabric loop: attach, then ``fabric.setup``, then train, clip, log and export.

Run:  python examples/recipes/fabric_loop.py                 (one CPU process)
      python examples/recipes/fabric_loop.py --devices 2     (DDP, 2 CPU processes on gloo)

The order matters:

1. ``MTA.attach(model, ...)`` on the bare model, BEFORE ``fabric.setup``: the heads become the submodule
   ``model.mta``, so the optimizer built next and DDP's parameter broadcast and gradient all-reduce see them.
2. The optimizer after attach (``model.parameters()`` now includes the heads).
3. ``model, optimizer = fabric.setup(model, optimizer)``: ``model`` is now a ``_FabricModule`` (around DDP
   when there are several processes). Keep the ``mta`` handle from attach: it holds the original module, its
   hooks sit on the original's submodules and fire through the wrapper; ``get_mta`` also finds it through
   the wrapper, and ``inference_state_dict`` accepts either.
4. Clip with ``mta.clip_grad_norm_``, not ``fabric.clip_gradients(model, optimizer, max_norm=...)``: Fabric
   takes ONE norm over every parameter of the optimizer, the heads included, so the heads' gradient would
   change how hard the stack is clipped (and λ1 = λ2 = 0 would no longer train exactly as without MTA).
   ``mta.clip_grad_norm_`` clips the stack by the bare model's norm and the heads by their own. With
   ``precision="16-mixed"`` (a GradScaler), unscale first: ``fabric.strategy.precision.unscale_gradients(
   optimizer)``. Under FSDP the parameters are sharded: use the strategy's own clipping there.
"""

from __future__ import annotations

import argparse
import tempfile
from typing import Any

import torch
from lightning.fabric import Fabric
from lightning.fabric.loggers import CSVLogger
from torch import nn
from torch.nn import functional as F

from mta_plugin import MTA, compare_to_bare, inference_state_dict
from mta_plugin.text import HashingTextEncoder

DIM, NUM_CLASSES, BOX_DIM, VOCAB, TOKENS = 16, 4, 7, 12, 5
CLASSES = ("car", "pedestrian", "cone", "bus")

MTA_CONFIG: dict[str, Any] = {
    "bla": {"tap": "qformer.{layer_index}", "layer": 2, "in_dim": DIM},
    "dca": {
        "cls_tap": "cls_head", "box_tap": "box_head", "caption_tap": "lm_head",
        "caption_projection": "output_embedding", "output_embedding": "lm_head.weight",
        "num_classes": NUM_CLASSES, "box_dim": BOX_DIM, "caption_dim": VOCAB, "dim": 16, "num_prompts": 4,
    },
}


class TinyStack(nn.Module):
    """A detector + captioner of the usual shape: encoder, Q-Former blocks, class / box heads, an LM head."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Linear(DIM, DIM)
        self.qformer = nn.ModuleList(nn.Linear(DIM, DIM) for _ in range(3))
        self.cls_head = nn.Linear(DIM, NUM_CLASSES)
        self.box_head = nn.Linear(DIM, BOX_DIM)
        self.token_embedding = nn.Embedding(TOKENS, DIM)
        self.lm_head = nn.Linear(DIM, VOCAB)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``x`` [N, DIM] object features -> class logits [N, C], boxes [N, 7], caption logits [N, T, V]."""
        h = torch.tanh(self.encoder(x))
        for block in self.qformer:
            h = h + torch.tanh(block(h))
        tokens = h[:, None, :] + self.token_embedding.weight[None]  # [N, T, DIM]
        return self.cls_head(h), self.box_head(h), self.lm_head(tokens)


def make_batch(step: int, rank: int, num_objects: int = 6) -> dict[str, Any]:
    """A deterministic batch for (step, rank): each rank of a DDP run sees its own data."""
    g = torch.Generator().manual_seed(1000 * rank + step)
    labels = torch.randint(NUM_CLASSES, (num_objects,), generator=g)
    caption_mask = torch.ones(num_objects, TOKENS, dtype=torch.bool)
    caption_mask[:, -1] = False  # the last position predicts the token after the caption
    return {
        "x": torch.randn(num_objects, DIM, generator=g),
        "labels": labels,
        "boxes": torch.randn(num_objects, BOX_DIM, generator=g),
        "tokens": torch.randint(VOCAB, (num_objects, TOKENS), generator=g),
        "captions": [f"a {CLASSES[int(c)]}" for c in labels],
        "query_index": torch.arange(num_objects),
        "caption_mask": caption_mask,
    }


def task_loss(outputs: tuple[torch.Tensor, ...], batch: dict[str, Any]) -> torch.Tensor:
    """The stack's own loss: classification + box L1 + caption cross-entropy."""
    cls, box, logits = outputs
    return (F.cross_entropy(cls, batch["labels"]) + F.l1_loss(box, batch["boxes"])
            + F.cross_entropy(logits.flatten(0, 1), batch["tokens"].flatten()))


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def setup(fabric: Fabric, config: dict[str, Any] | None = None, seed: int = 0,
          lr: float = 1e-2) -> tuple[Any, torch.optim.Optimizer, MTA]:
    """Build the stack, attach MTA (heads first), build the optimizer, then ``fabric.setup`` both."""
    torch.manual_seed(seed)
    net = TinyStack()
    mta = MTA.attach(net, config or MTA_CONFIG, text_encoder=HashingTextEncoder(dim=8))  # 1. attach
    optimizer = torch.optim.AdamW(net.parameters(), lr=lr)  # 2. after attach: holds the heads
    model, optimizer = fabric.setup(net, optimizer)  # 3. wrap (DDP syncs the heads with the stack)
    return model, optimizer, mta


def train(fabric: Fabric, model: Any, optimizer: torch.optim.Optimizer, mta: MTA, steps: int,
          max_norm: float = 1.0) -> list[float]:
    """The training loop; returns the total loss of each step."""
    losses = []
    for step in range(steps):
        batch = to_device(make_batch(step, fabric.global_rank), fabric.device)
        with mta.step():  # arms the hooks for this forward (through the Fabric wrapper)
            task = task_loss(model(batch["x"]), batch)
            out = mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                              caption_mask=batch["caption_mask"])
            loss = task + out.loss
            optimizer.zero_grad()
            fabric.backward(loss)
        mta.clip_grad_norm_(max_norm)  # 4. stack and heads each by its own norm
        optimizer.step()
        logged = {"train/loss": loss.detach(), "train/loss_task": task.detach()}
        logged.update({f"train/{k}": v.detach() for k, v in out.loss_dict().items()})
        logged.update({f"train/mta/{k}": v for k, v in mta.diagnostics(out).items()})
        fabric.log_dict(logged, step=step)
        losses.append(float(loss.detach()))
    return losses


def export_bare(model: Any) -> tuple[TinyStack, Any]:
    """A fresh bare stack loaded (strict) with the trained weights, and the proof it equals the trained one."""
    original = model.module if hasattr(model, "module") else model  # the `net` given to fabric.setup
    bare = TinyStack()
    bare.load_state_dict(inference_state_dict(original), strict=True)  # no `mta.*` key
    example = (make_batch(0, 0)["x"].to(next(original.parameters()).device),)
    return bare, compare_to_bare(original, bare, example)


def run(fabric: Fabric, steps: int) -> None:
    model, optimizer, mta = setup(fabric)
    losses = train(fabric, model, optimizer, mta, steps)
    fabric.print(f"loss {losses[0]:.4f} -> {losses[-1]:.4f} | heads: {sum(p.numel() for p in mta.parameters())} "
                 "parameters")
    if fabric.is_global_zero:
        _, report = export_bare(model)
        fabric.print(f"export: {report.summary}")
    for logger in fabric.loggers:
        logger.finalize("success")  # writes the CSV rows still buffered


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", type=int, default=1)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--log-dir", default=None, help="CSV logs (default: a temporary folder)")
    args = parser.parse_args(argv)
    log_dir = args.log_dir or tempfile.mkdtemp(prefix="mta_fabric_")
    strategy = "ddp" if args.devices > 1 else "auto"
    fabric = Fabric(accelerator="cpu", devices=args.devices, strategy=strategy, loggers=CSVLogger(log_dir))
    fabric.launch()
    run(fabric, args.steps)
    fabric.print(f"logs: {log_dir}")


if __name__ == "__main__":
    main()
