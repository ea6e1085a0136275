"""BLA's balance on a stack we did not shape: the 0.1 choices against the defaults, through the gradient monitor.

A lift-splat-shoot-like stack (conv + BatchNorm2d + dropout camera encoder, learned queries, class and box heads
whose box code is denormalised to metres as BEV heads do, a Q-Former of residual blocks over the box token, a GRU
language model) trained in a plain PyTorch loop with AdamW. Three arms, the same initialisation, data and
dropout draws (the heads never draw from the global stream): MTA with λ1 = λ2 = 0 (the baseline's training), MTA
with BLA's open choices as 0.1 had them (raw q_ℓ, PyTorch's init of Φ^Q), MTA with the defaults (q_ℓ
layer-normed, Φ^Q's last layer zero-initialised). It prints the first L_BLA, and per group the mean over the steps
of ‖λ1·∇BLA‖ / ‖∇task‖ and the ratio of Adam's mean √v to the λ = 0 arm's at the last step.

    python benchmarks/bench_bla_balance.py                  # 60 steps, the embedded MiniLM as T
    python benchmarks/bench_bla_balance.py --steps 20 --text hashing
"""

from __future__ import annotations

import argparse
import math
import statistics

import torch
from torch import nn

from mta_plugin import MTA
from mta_plugin.monitor import GradientMonitor

B, Q, M, T, VOCAB, H, CLASSES, BOX = 4, 12, 8, 9, 500, 64, 10, 10
WORDS = ["car", "truck", "bus", "pedestrian", "cone", "barrier", "bicycle", "trailer"]
GROUPS = ["det", "cap.box_token", "cap.blocks.0", "cap.blocks.1", "cap.blocks.3", "cap.lm"]


class Stack(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.det = nn.ModuleDict({
            "cam": nn.Sequential(nn.Conv2d(3, H, 3, padding=1), nn.BatchNorm2d(H), nn.ReLU(), nn.Dropout(0.1)),
            "cls": nn.Linear(H, CLASSES), "box": nn.Linear(H, BOX)})
        self.queries = nn.Parameter(torch.randn(Q, H) * 0.1)
        self.cap = nn.ModuleDict({
            "box_token": nn.Linear(BOX, H),
            "blocks": nn.ModuleList([nn.Sequential(nn.LayerNorm(H), nn.Linear(H, H), nn.GELU()) for _ in range(4)]),
            "word": nn.Embedding(VOCAB, H), "lm": nn.GRU(H, H, batch_first=True), "vocab": nn.Linear(H, VOCAB)})

    def forward(self, images: torch.Tensor, tokens: torch.Tensor, query: torch.Tensor, targets: torch.Tensor):
        bev = self.det["cam"](images).mean(dim=(2, 3))
        q = torch.tanh(self.queries[None] + bev[:, None])
        cls, box = self.det["cls"](q), self.det["box"](q) * 25.0  # denormalised to metres, as BEV heads decode
        sample = torch.arange(M) % B
        x = self.cap["box_token"](box[sample, query])
        for block in self.cap["blocks"]:
            x = x + block(x)
        hidden, _ = self.cap["lm"](self.cap["word"](tokens[:, :-1]), x[None].contiguous())
        logits = self.cap["vocab"](hidden)
        loss_det = nn.functional.cross_entropy(cls[sample, query], targets[:, 0]) + \
            nn.functional.l1_loss(box[sample, query], targets[:, 1:].float())
        loss_lm = nn.functional.cross_entropy(logits.flatten(0, 1), tokens[:, 1:].flatten())
        return 10.0 * loss_det + loss_lm, torch.stack([sample, query], 1), logits


def batch(step: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(step)
    tokens = torch.randint(0, VOCAB, (M, T), generator=g)
    targets = torch.cat([torch.randint(0, CLASSES, (M, 1), generator=g),
                         torch.randint(-40, 40, (M, BOX), generator=g)], 1)
    return torch.randn(B, 3, 8, 8, generator=g), tokens, torch.randperm(Q, generator=g)[:M], targets


def captions(tokens: torch.Tensor, targets: torch.Tensor) -> list[str]:
    return [f"a {WORDS[int(c) % 8]} about {abs(int(t[1]))} meters away, {'moving' if int(tok[1]) % 2 else 'parked'}"
            for c, t, tok in zip(targets[:, 0], targets, tokens)]


def run(label: str, bla: dict, weights: float, steps: int, text: object) -> list[dict[str, float]]:
    torch.manual_seed(0)
    stack = Stack()
    cfg = {"bla": {"tap": "cap.blocks.{layer_index}", "layer": 2, "in_dim": H, "weight": weights, **bla},
           "dca": {"enabled": False}, "monitor": {"every_n_steps": 1, "groups": GROUPS}}
    mta = MTA.attach(stack, cfg, text_encoder=text)
    monitor = GradientMonitor.from_controller(mta)
    opt = torch.optim.AdamW(stack.parameters(), lr=1e-3)
    first = math.nan
    for step in range(steps):
        images, tokens, query, targets = batch(step)
        with mta.step():
            task, query_index, _ = stack(images, tokens, query, targets)
            out = mta.compute(captions=captions(tokens, targets))
            monitor.before_backward(step, out)
            (task + out.loss).backward()
        monitor.after_backward(step, opt)
        if step == 0:
            first = float(out.bla.detach())
        mta.clip_grad_norm_(35.0)
        opt.step()
        opt.zero_grad()
    print(f"{label:28s} first L_BLA {first:10.4g}")
    return list(monitor.history)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--text", choices=["minilm", "hashing"], default="minilm")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from mta_plugin.text import HashingTextEncoder, build_text_encoder

    text = build_text_encoder({"kind": "minilm"}) if args.text == "minilm" else HashingTextEncoder(dim=384)
    arms = {"lambda=0": ({}, 0.0), "0.1 (raw q, default init)": ({"input_norm": "none", "init": "default"}, 1.0),
            "default (LN q, zero last)": ({}, 1.0)}
    history = {label: run(label, bla, w, args.steps, text) for label, (bla, w) in arms.items()}
    base = history["lambda=0"]
    for label in list(arms)[1:]:
        recs = history[label]
        norm = statistics.fmean(r["grad_stack_preclip"] for r in recs)
        print(f"--- {label}: pre-clip norm, mean over steps: {norm:.4g} "
              f"(lambda=0: {statistics.fmean(r['grad_stack_preclip'] for r in base):.4g})")
        print(f"{'group':18s} {'|BLA|/|task|':>13s} {'sqrt(v) / lambda=0':>19s}")
        for g in GROUPS:
            ratio = statistics.fmean(r[f"{g}/grad_bla"] / r[f"{g}/grad_task"] for r in recs
                                     if r.get(f"{g}/grad_task", 0) > 0)
            v = recs[-1].get(f"{g}/adam_sqrt_v", math.nan) / base[-1].get(f"{g}/adam_sqrt_v", math.nan)
            print(f"{g:18s} {ratio:13.3g} {v:19.3g}")


if __name__ == "__main__":
    main()
