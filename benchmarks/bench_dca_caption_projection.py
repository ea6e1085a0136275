"""Φ^cap at real LLM vocabularies: the options for DCA's captioning projection, side by side.

ô, the captioning logits of an object, is ``[T, V]`` with V a real vocabulary (32,000 LLaMA-7B, 128,256
Llama 3.x). The options, each reducing ô over the caption's tokens first (masked mean), then projecting
to the prompt width D = 256:

* ``old``          the 0.1 default: an MLP with hidden width max(V, D), a V × V layer (counted, never built);
* ``width_raw``    MLP V → D → D on the raw token-mean logits (``caption_rank: null, caption_norm: none``);
* ``width``        the same after a layer norm over V (``caption_rank: null``);
* ``rank64_raw``   first layer factorised V → 64 → D → D, raw logits (``caption_norm: none``);
* ``rank64``       factorised, after the layer norm over V (the default: ``caption_rank: 64, caption_norm:
                  layernorm``);
* ``rank16``       the same with rank 16;
* ``lm_embed``     ô reduced through the LM's own output embedding, mean_t softmax(ô_t) · W_out, so Φ^cap's
                  input is the LM width d (an extra input the user would name; measured here, not shipped).

For each: parameters, time and peak memory of one forward + backward + AdamW step of the DCA head with
M captioned objects (the ``[M, T, V]`` logits' gradient included, since DCA trains the captioner through
ô), and a learnability check: the DCA head alone trained on a synthetic task whose detection and caption
sides both derive from a hidden object code (caption logits = hidden states · W_outᵀ of a random LM head),
then top-1 retrieval (detection → caption) among held-out objects. One process, one run, all options.

    python benchmarks/bench_dca_caption_projection.py                    # V = 32,000 and 128,256
    python benchmarks/bench_dca_caption_projection.py --vocab 128256 --steps 300
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

import torch
from torch import nn

from mta_plugin.heads import DCAHead, masked_mean_over_tokens

D, LATENT, D_LM, CLASSES, BOX = 256, 8, 256, 10, 10
OPTIONS = ["width_raw", "width", "rank64_raw", "rank64", "rank16", "lm_embed"]


class LMEmbeddingDCA(nn.Module):
    """DCA with ô reduced through the LM's output embedding: mean_t softmax(ô_t) · W_out (input width d)."""

    def __init__(self, w_out: torch.Tensor) -> None:
        super().__init__()
        self.w_out = w_out  # the LM's (frozen) output embedding [V, d]; not a parameter of the head
        self.inner = DCAHead(CLASSES, BOX, w_out.shape[1], dim=D, caption_rank=None, caption_norm="none")

    def forward(self, cls: torch.Tensor, box: torch.Tensor, logits: torch.Tensor, mask: torch.Tensor):
        probs = logits.softmax(dim=-1)  # an [M, T, V] temporary: the cost of this option
        expected = masked_mean_over_tokens(probs, mask) @ self.w_out
        return self.inner(cls, box, expected)


class LogitDCA(nn.Module):
    """The shipped path: masked mean of the logits, then the DCA head (Φ^cap as configured)."""

    def __init__(self, vocab: int, rank: int | None, norm: str) -> None:
        super().__init__()
        self.inner = DCAHead(CLASSES, BOX, vocab, dim=D, caption_rank=rank, caption_norm=norm)

    def forward(self, cls: torch.Tensor, box: torch.Tensor, logits: torch.Tensor, mask: torch.Tensor):
        return self.inner(cls, box, masked_mean_over_tokens(logits, mask))


def old_default_parameters(vocab: int) -> int:
    """Φ^cap of the 0.1 default (hidden max(V, D)) plus the rest of the head, counted without building it."""
    cap = vocab * vocab + vocab + vocab * D + D
    rest = sum(p.numel() for n, p in DCAHead(CLASSES, BOX, 8, dim=D).named_parameters() if "cap_proj" not in n)
    return cap + rest


def build(option: str, vocab: int, w_out: torch.Tensor) -> nn.Module:
    torch.manual_seed(0)
    if option == "lm_embed":
        return LMEmbeddingDCA(w_out)
    rank = {"width": None, "rank64": 64, "rank16": 16}[option.removesuffix("_raw")]
    return LogitDCA(vocab, rank, "none" if option.endswith("_raw") else "layernorm")


class Task:
    """Objects with a hidden code z: class/box from z on the detection side, LM hidden states from z on the other."""

    def __init__(self, vocab: int, tokens: int, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.g = g
        self.tokens = tokens
        self.to_cls = torch.randn(LATENT, CLASSES, generator=g)
        self.to_box = torch.randn(LATENT, BOX, generator=g)
        self.to_hidden = torch.randn(LATENT, D_LM, generator=g)
        self.w_out = torch.randn(vocab, D_LM, generator=g) / D_LM**0.5

    def sample(self, m: int) -> tuple[torch.Tensor, ...]:
        z = torch.randn(m, LATENT, generator=self.g)
        cls = z @ self.to_cls + 0.1 * torch.randn(m, CLASSES, generator=self.g)
        box = z @ self.to_box + 0.1 * torch.randn(m, BOX, generator=self.g)
        hidden = (z @ self.to_hidden)[:, None] + 0.3 * torch.randn(m, self.tokens, D_LM, generator=self.g)
        logits = hidden @ self.w_out.t()
        mask = torch.ones(m, self.tokens, dtype=torch.bool)
        mask[:, : self.tokens // 4] = False  # the visual-prefix positions carry no caption token
        return cls, box, logits, mask


def step_cost(model: nn.Module, batch: tuple[torch.Tensor, ...], reps: int) -> dict[str, float]:
    cls, box, logits, mask = batch
    logits = logits.clone().requires_grad_(True)  # the captioner's output: DCA's gradient reaches it
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        logits.grad = None
        model(cls, box, logits, mask).loss.backward()
        opt.step()

    before = _status_kib("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:  # reset the peak-RSS counter (VmHWM) to the current RSS
        f.write("5")
    step()  # the first step: gradients, AdamW state and the step's temporaries all come into being
    peak_mib = (_status_kib("VmHWM") - before) / 1024
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return {"step_ms": statistics.median(times) * 1e3, "first_step_mib": peak_mib}


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def learnability(model: nn.Module, task: Task, steps: int, m: int, held_out: int, lr: float) -> dict[str, float]:
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr)
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        model(*task.sample(m)).loss.backward()
        opt.step()
    cls, box, logits, mask = task.sample(held_out)
    with torch.no_grad():
        inner = model.inner
        p_det = inner.embed_detection(cls, box)
        if isinstance(model, LMEmbeddingDCA):
            p_cap = inner.embed_caption(masked_mean_over_tokens(logits.softmax(-1), mask) @ model.w_out)
        else:
            p_cap = inner.embed_caption(masked_mean_over_tokens(logits, mask))
        sim = nn.functional.normalize(p_det, dim=-1) @ nn.functional.normalize(p_cap, dim=-1).t()
        top1 = (sim.argmax(dim=1) == torch.arange(held_out)).float().mean().item()
    return {"top1": top1, "chance": 1.0 / held_out}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vocab", type=int, nargs="+", default=[32_000, 128_256])
    parser.add_argument("--objects", type=int, default=8, help="captioned objects per step (M) for the cost")
    parser.add_argument("--learn-objects", type=int, default=32, help="objects per step of the learnability check")
    parser.add_argument("--tokens", type=int, default=32, help="logit positions per object (T)")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--steps", type=int, default=800, help="training steps of the learnability check")
    parser.add_argument("--learn-vocab", type=int, nargs="*", default=[32_000],
                        help="vocabularies at which the learnability check runs (it is the slow part)")
    parser.add_argument("--held-out", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--options", nargs="+", default=OPTIONS, choices=OPTIONS)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    options = args.options
    rows: list[dict[str, Any]] = []
    for vocab in args.vocab:
        task = Task(vocab, args.tokens)
        rows.append({"vocab": vocab, "option": "old", "params": old_default_parameters(vocab)})
        for option in options:
            model = build(option, vocab, task.w_out)
            row: dict[str, Any] = {"vocab": vocab, "option": option}
            row["params"] = sum(p.numel() for p in model.parameters())
            row.update(step_cost(model, task.sample(args.objects), args.reps))
            if vocab in args.learn_vocab:
                model = build(option, vocab, task.w_out)
                learn_task = Task(vocab, args.tokens, seed=1)
                row.update(learnability(model, learn_task, args.steps, args.learn_objects, args.held_out, args.lr))
            rows.append(row)
            print(json.dumps(row), flush=True)
    print()
    print(f"M = {args.objects} objects, T = {args.tokens} positions, D = {D}, {args.threads} thread(s), "
          f"learnability: {args.steps} steps of {args.learn_objects} objects at lr {args.lr}, top-1 among "
          f"{args.held_out} held-out objects (chance {1 / args.held_out:.3f}); "
          f"load average {os.getloadavg()[0]:.2f}")
    print("| V | option | head parameters | step (ms) | first step's memory (MiB) | held-out top-1 |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if r["option"] == "old":
            print(f"| {r['vocab']:,} | old (hidden max(V, D)) | {r['params']:,} | not built | "
                  f"{r['params'] * 16 / 2**30:.1f} GiB with AdamW | — |")
        else:
            top1 = f"{r['top1']:.3f}" if "top1" in r else "not run"
            print(f"| {r['vocab']:,} | {r['option']} | {r['params']:,} | {r['step_ms']:.1f} | "
                  f"{r['first_step_mib']:.0f} | {top1} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
