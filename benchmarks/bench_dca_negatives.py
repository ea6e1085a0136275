"""Why ``experiment=tod3cap`` gathers DCA negatives across ranks: held-out retrieval with 7 vs 8·W − 1 negatives.

At one sample per GPU a TOD3Cap step captions at most M = 8 objects, so DCA's CLIP loss sees at most 7
negatives per object. With ``dca.gather_distributed: true`` each rank scores its 8 objects against the
8·W objects of all W ranks. This script trains the real :class:`~mta_plugin.heads.dca.DCAHead` on
synthetic paired features (detection side ``(ĉ, b̂)`` and caption side ``ô`` are noisy linear views of
one latent per object) with **the same objects per step in both arms** (W ranks × 8), so the only
difference is which rows serve as negatives:

* ``local``: each simulated rank's loss is the 8 × 8 InfoNCE of its own objects (``gather=False``);
* ``gather``: each rank's loss is its 8 rows against all 8·W rows, the other ranks' rows without gradient
  (exactly what :func:`mta_plugin.losses.gather_with_grad` gives each rank under DDP); the ranks'
  losses are averaged, as DDP averages their gradients.

It reports held-out det→cap top-1 retrieval among ``--pool`` candidates and the held-out InfoNCE
loss, mean ± std over ``--seeds`` seeds, one process, CPU.

    python benchmarks/bench_dca_negatives.py                      # W in 1 2 4 8, 3 seeds (~1 min, 2 cores)
    python benchmarks/bench_dca_negatives.py --world 1 8 --steps 600 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

import torch
import torch.nn.functional as F

from mta_plugin.heads.dca import DCAHead
from mta_plugin.losses import clip_contrastive_loss

PER_RANK = 8  # TOD3Cap: 8 captioned objects per sample, one sample per GPU


class PairedViews:
    """Latent ``z`` → class scores, box code and caption features (noisy linear views of ``z``)."""

    def __init__(self, latent: int, vocab: int, noise: float, seed: int) -> None:
        g = torch.Generator().manual_seed(10_000 + seed)
        self.latent, self.noise = latent, noise
        self.to_cls = torch.randn(latent, 10, generator=g)
        self.to_box = torch.randn(latent, 10, generator=g)
        self.to_cap = torch.randn(latent, vocab, generator=g) / latent**0.5

    def sample(self, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        z = torch.randn(n, self.latent, generator=g)

        def view(w: torch.Tensor) -> torch.Tensor:
            x = z @ w
            return x + self.noise * x.std() * torch.randn(x.shape, generator=g)

        return view(self.to_cls), view(self.to_box), view(self.to_cap)


def gathered_rank_losses(p_det: torch.Tensor, p_cap: torch.Tensor, scale: torch.Tensor, world: int) -> torch.Tensor:
    """Mean over ranks of each rank's CLIP loss against all ranks' rows (others' rows detached, as under DDP)."""
    a_n, b_n = F.normalize(p_det, dim=-1), F.normalize(p_cap, dim=-1)
    losses = []
    for r in range(world):
        local = slice(r * PER_RANK, (r + 1) * PER_RANK)
        keep = torch.zeros(a_n.shape[0], 1, dtype=torch.bool)
        keep[local] = True
        a_all = torch.where(keep, a_n, a_n.detach())
        b_all = torch.where(keep, b_n, b_n.detach())
        targets = torch.arange(local.start, local.stop)
        loss_ab = F.cross_entropy(scale * a_n[local] @ b_all.t(), targets)
        loss_ba = F.cross_entropy(scale * b_n[local] @ a_all.t(), targets)
        losses.append(0.5 * (loss_ab + loss_ba))
    return torch.stack(losses).mean()


def local_rank_losses(p_det: torch.Tensor, p_cap: torch.Tensor, scale: torch.Tensor, world: int) -> torch.Tensor:
    """Mean over ranks of each rank's 8 × 8 CLIP loss (``gather=False``)."""
    parts = [clip_contrastive_loss(p_det[r * PER_RANK:(r + 1) * PER_RANK], p_cap[r * PER_RANK:(r + 1) * PER_RANK],
                                   scale)[0] for r in range(world)]
    return torch.stack(parts).mean()


@torch.no_grad()
def held_out(head: DCAHead, data: PairedViews, pool: int, pools: int, seed: int) -> dict[str, float]:
    """det→cap top-1 among ``pool`` candidates and the InfoNCE loss, averaged over ``pools`` fresh pools."""
    g = torch.Generator().manual_seed(20_000 + seed)
    head.eval()
    top1, loss = [], []
    for _ in range(pools):
        cls, box, cap = data.sample(pool, g)
        out = head(cls, box, cap)
        p_det = F.normalize(head.embed_detection(cls, box), dim=-1)
        p_cap = F.normalize(head.embed_caption(cap), dim=-1)
        top1.append(float((p_det @ p_cap.t()).argmax(dim=-1).eq(torch.arange(pool)).float().mean()))
        loss.append(float(out.loss))
    head.train()
    return {"top1": statistics.fmean(top1), "loss": statistics.fmean(loss)}


def train_one(arm: str, world: int, seed: int, args: argparse.Namespace) -> dict[str, float]:
    data = PairedViews(args.latent, args.vocab, args.noise, seed)
    torch.manual_seed(seed)
    head = DCAHead(num_classes=10, box_dim=10, caption_dim=args.vocab, dim=args.dim, num_prompts=16)
    optimizer = torch.optim.AdamW(head.parameters(), lr=args.lr, weight_decay=0.01)
    g = torch.Generator().manual_seed(seed)
    rows = world * PER_RANK
    loss_fn = gathered_rank_losses if arm == "gather" else local_rank_losses
    for _ in range(args.steps):
        cls, box, cap = data.sample(rows, g)
        p_det, p_cap = head.embed_detection(cls, box), head.embed_caption(cap)
        loss = loss_fn(p_det, p_cap, head.clip.scale(), world)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return held_out(head, data, args.pool, args.pools, seed)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", type=int, nargs="+", default=[1, 2, 4, 8], help="simulated ranks W")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--vocab", type=int, default=512, help="width of the caption features ô")
    parser.add_argument("--latent", type=int, default=16)
    parser.add_argument("--noise", type=float, default=0.5, help="noise std relative to each view's std")
    parser.add_argument("--dim", type=int, default=64, help="D of the DCA head")
    parser.add_argument("--pool", type=int, default=64, help="held-out retrieval candidates")
    parser.add_argument("--pools", type=int, default=20)
    parser.add_argument("--json", default=None, help="also write the results here")
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    start, results = time.perf_counter(), []
    print(f"loadavg {os.getloadavg()[0]:.2f}; {args.steps} steps, {args.seeds} seeds, pool {args.pool}")
    print(f"{'W':>3} {'negatives':>9} {'arm':>7} {'top1 mean ± std':>18} {'held-out loss':>16}")
    for world in args.world:
        for arm in ("local", "gather") if world > 1 else ("local",):
            runs = [train_one(arm, world, s, args) for s in range(args.seeds)]
            top1 = [r["top1"] for r in runs]
            loss = [r["loss"] for r in runs]
            negatives = PER_RANK * (world if arm == "gather" else 1) - 1
            row: dict[str, Any] = {"world": world, "arm": arm, "negatives": negatives, "top1": top1, "loss": loss}
            results.append(row)
            sd = statistics.stdev(top1) if len(top1) > 1 else float("nan")
            print(f"{world:>3} {negatives:>9} {arm:>7} {statistics.fmean(top1):>10.3f} ± {sd:.3f} "
                  f"{statistics.fmean(loss):>16.3f}")
    print(f"wall {time.perf_counter() - start:.0f} s, loadavg {os.getloadavg()[0]:.2f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump({"args": vars(args), "results": results}, handle, indent=2)


if __name__ == "__main__":
    main()
