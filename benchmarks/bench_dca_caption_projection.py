"""Φ^cap at real LLM vocabularies: the options for DCA's captioning projection, side by side.

ô, the captioning logits of an object, is ``[T, V]`` with V a real vocabulary (32,000 LLaMA-7B, 128,256
Llama 3.x). The options, each reducing ô over the caption's tokens first (masked mean), then projecting
to the prompt width D = 256:

* ``old``              the 0.1 default: an MLP with hidden width max(V, D), a V × V layer (counted, never built);
* ``output_embedding`` THE DEFAULT (``mta.dca.caption_projection: auto`` when the LM exposes
                      ``get_output_embeddings()``): LN_H(LN_V(ô̄) · W_out) / √d, W_out the LM's frozen output
                      embedding [V, d] (detached, not owned), then an MLP d → D → D; no trainable V-wide weight;
* ``rank64``           ``caption_projection: low_rank`` (the fallback without W_out): first
                      layer factorised V → 64 → D → D after a layer norm over V (``caption_rank: 64``);
* ``rank64_raw``       the same on the raw logits (``caption_norm: none``);
* ``rank16``           rank 16;
* ``width``            MLP V → D → D after the layer norm (``caption_rank: null``); ``width_raw`` on raw logits;
* ``output_embedding_nosqrth`` output_embedding without the 1/√d (the first version of this default);
* ``rank64_sqrtv``     rank64 with the layer-normed input scaled by 1/√V (unit norm); not shipped;
* ``rank64_v``         rank64 with the layer-normed input scaled by 1/V; not shipped;
* ``random_proj``      LN_V(ô̄) · R, R a fixed random [V, d] / √V (a non-persistent buffer), then LN and
                      MLP d → D → D; needs no LM weight; not shipped;
* ``lm_embed``         mean_t softmax(ô_t) · W_out (an [M, T, V] temporary), then an MLP; not shipped.

For each: parameters, time and peak memory of one forward + backward + AdamW step of the DCA head with
M captioned objects (the ``[M, T, V]`` logits' gradient included, since DCA trains the captioner through
ô), with its ratio to ``rank64`` at the same V in the same run, and a learnability check: the DCA head
alone trained on a synthetic task whose detection and caption sides both derive from a hidden object code
(caption logits = hidden states · W_outᵀ of a random LM head, d = 256), then top-1 retrieval (detection →
caption) among held-out objects, the caption side's prompt-attention entropy (nats; ln 16 = 2.77 uniform,
0 = every object pools to one prompt: the collapse that silences DCA) at step 20 and after training, and
L_DCA over the last 50 steps (chance: ln 32 = 3.47). The learnability check feeds the head the logits'
token mean, computed as (token-mean hidden state) · W_outᵀ: equal to the mean of the logits by linearity,
at 1/T of the cost (``lm_embed``, not linear in ô, gets the full logits and is off by default). One
process, one run, all options.

    python benchmarks/bench_dca_caption_projection.py                    # V = 32,000 and 128,256, 800 steps
    python benchmarks/bench_dca_caption_projection.py --vocab 128256 --learn-options output_embedding rank64
    python benchmarks/bench_dca_caption_projection.py --learn-vocab --options output_embedding rank64 --reps 20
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

from mta_plugin.heads import DCAHead, masked_mean_over_tokens, project_through_output_embedding

D, LATENT, D_LM, CLASSES, BOX = 256, 8, 256, 10, 10
OPTIONS = ["output_embedding", "output_embedding_nosqrth", "rank64", "rank64_raw", "rank16", "width", "width_raw",
           "rank64_sqrtv", "rank64_v", "random_proj", "lm_embed"]
DEFAULT_OPTION = "output_embedding"  # what `mta.dca.caption_projection: auto` builds when the LM exposes W_out
BASELINE = "rank64"  # `low_rank`, the reference of the cost ratios


class CaptionDCA(nn.Module):
    """A DCA head behind a caption reduction: ``inner(cls, box, self.caption_features(logits, mask))``."""

    inner: DCAHead

    def caption_features(self, logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return masked_mean_over_tokens(logits, mask)

    def forward(self, cls: torch.Tensor, box: torch.Tensor, logits: torch.Tensor, mask: torch.Tensor):
        return self.inner(cls, box, self.caption_features(logits, mask))


class LogitDCA(CaptionDCA):
    """The shipped paths: masked mean of the logits, then the DCA head (Φ^cap as configured)."""

    def __init__(self, vocab: int, rank: int | None, norm: str, projection: str = "low_rank",
                 w_out: torch.Tensor | None = None) -> None:
        super().__init__()
        self.inner = DCAHead(CLASSES, BOX, vocab, dim=D, caption_rank=rank, caption_norm=norm,
                             caption_projection=projection, output_embedding=w_out)


class LMEmbeddingDCA(CaptionDCA):
    """DCA with ô reduced through the LM's output embedding: mean_t softmax(ô_t) · W_out (input width d)."""

    def __init__(self, w_out: torch.Tensor) -> None:
        super().__init__()
        self.w_out = w_out  # the LM's (frozen) output embedding [V, d]; not a parameter of the head
        self.inner = DCAHead(CLASSES, BOX, w_out.shape[1], dim=D, caption_rank=None, caption_norm="none")

    def caption_features(self, logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        probs = logits.softmax(dim=-1)  # an [M, T, V] temporary: the cost of this option
        return masked_mean_over_tokens(probs, mask) @ self.w_out


class ScaledDCA(CaptionDCA):
    """rank64 with the layer-normed token-mean logits scaled by ``scale`` (1/√V: unit norm; 1/V)."""

    def __init__(self, vocab: int, scale: float) -> None:
        super().__init__()
        self.scale = scale
        self.inner = DCAHead(CLASSES, BOX, vocab, dim=D, caption_rank=64, caption_norm="none")

    def caption_features(self, logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = masked_mean_over_tokens(logits, mask)
        return nn.functional.layer_norm(x, x.shape[-1:]) * self.scale


class ScaledOutputEmbeddingDCA(CaptionDCA):
    """output_embedding without its 1/√d: the layer-normed LM-width features at norm √d (the first version)."""

    def __init__(self, w_out: torch.Tensor) -> None:
        super().__init__()
        self.w_out = w_out
        self.inner = DCAHead(CLASSES, BOX, w_out.shape[1], dim=D, caption_rank=None, caption_norm="none")

    def caption_features(self, logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = project_through_output_embedding(masked_mean_over_tokens(logits, mask), self.w_out)
        return h * h.shape[-1] ** 0.5


class RandomProjectionDCA(CaptionDCA):
    """LN_V(token-mean logits) @ R, R a fixed random [V, D_LM] / √V (a non-persistent buffer), then LN and MLP."""

    def __init__(self, vocab: int) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(1234)
        self.register_buffer("proj", torch.randn(vocab, D_LM, generator=g) / vocab**0.5, persistent=False)
        self.inner = DCAHead(CLASSES, BOX, D_LM, dim=D, caption_rank=None, caption_norm="layernorm")

    def caption_features(self, logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = masked_mean_over_tokens(logits, mask)
        return nn.functional.layer_norm(x, x.shape[-1:]) @ self.proj


def old_default_parameters(vocab: int) -> int:
    """Φ^cap of the 0.1 default (hidden max(V, D)) plus the rest of the head, counted without building it."""
    cap = vocab * vocab + vocab + vocab * D + D
    rest = sum(p.numel() for n, p in DCAHead(CLASSES, BOX, 8, dim=D).named_parameters() if "cap_proj" not in n)
    return cap + rest


def build(option: str, vocab: int, w_out: torch.Tensor) -> CaptionDCA:
    torch.manual_seed(0)
    if option == "lm_embed":
        return LMEmbeddingDCA(w_out)
    if option == "output_embedding":
        return LogitDCA(vocab, None, "layernorm", "output_embedding", w_out)
    if option == "output_embedding_nosqrth":
        return ScaledOutputEmbeddingDCA(w_out)
    if option == "rank64_sqrtv":
        return ScaledDCA(vocab, vocab**-0.5)
    if option == "rank64_v":
        return ScaledDCA(vocab, 1.0 / vocab)
    if option == "random_proj":
        return RandomProjectionDCA(vocab)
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

    def sample(self, m: int, reduced: bool = False) -> tuple[torch.Tensor, ...]:
        """``cls, box, logits [m, T, V], mask [m, T]``; ``reduced``: the logits' masked token mean as ``[m, 1, V]``.

        Logits are linear in the hidden states, so ``reduced`` gives exactly the head's input
        ``masked_mean_t(ô)`` (up to float rounding) from the same random draws, at 1/T of the cost; it is
        wrong only for options that are not linear in ô before the token mean (``lm_embed``'s softmax).
        """
        z = torch.randn(m, LATENT, generator=self.g)
        cls = z @ self.to_cls + 0.1 * torch.randn(m, CLASSES, generator=self.g)
        box = z @ self.to_box + 0.1 * torch.randn(m, BOX, generator=self.g)
        hidden = (z @ self.to_hidden)[:, None] + 0.3 * torch.randn(m, self.tokens, D_LM, generator=self.g)
        mask = torch.ones(m, self.tokens, dtype=torch.bool)
        mask[:, : self.tokens // 4] = False  # the visual-prefix positions carry no caption token
        if reduced:
            logits = (masked_mean_over_tokens(hidden, mask) @ self.w_out.t())[:, None]
            return cls, box, logits, torch.ones(m, 1, dtype=torch.bool)
        return cls, box, hidden @ self.w_out.t(), mask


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


def learnability(model: CaptionDCA, task: Task, steps: int, m: int, held_out: int, lr: float) -> dict[str, float]:
    """Train the head alone for ``steps`` AdamW steps; held-out top-1 and the prompt-attention entropies.

    ``entropy_20`` is the caption side's prompt-attention entropy (nats, ln 16 = 2.77 uniform) at step 20,
    ``entropy`` and ``entropy_det`` both sides' on the held-out objects after training, ``loss`` the mean
    L_DCA over the last 50 steps (ln m = chance), ``cap_norm`` the mean ‖Φ^cap(ô)‖ on the held-out objects.
    """
    reduced = not isinstance(model, LMEmbeddingDCA)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr)
    losses, entropy_20 = [], float("nan")
    for i in range(steps):
        opt.zero_grad(set_to_none=True)
        out = model(*task.sample(m, reduced))
        out.loss.backward()
        opt.step()
        losses.append(out.loss.item())
        if i == 20:
            entropy_20 = out.attention_entropy.item()
    cls, box, logits, mask = task.sample(held_out, reduced)
    with torch.no_grad():
        inner = model.inner
        out = inner(cls, box, model.caption_features(logits, mask))
        p_det = inner.embed_detection(cls, box)
        x_cap = inner.caption_input(model.caption_features(logits, mask))
        p_cap = inner.prompts(x_cap)
        sim = nn.functional.normalize(p_det, dim=-1) @ nn.functional.normalize(p_cap, dim=-1).t()
        top1 = (sim.argmax(dim=1) == torch.arange(held_out)).float().mean().item()
    tail = losses[-50:]
    return {"top1": top1, "chance": 1.0 / held_out, "entropy_20": entropy_20,
            "entropy": out.attention_entropy.item(), "entropy_det": out.attention_entropy_det.item(),
            "loss": sum(tail) / len(tail), "cap_norm": x_cap.norm(dim=-1).mean().item()}


def main() -> None:
    global D_LM
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vocab", type=int, nargs="+", default=[32_000, 128_256])
    parser.add_argument("--objects", type=int, default=8, help="captioned objects per step (M) for the cost")
    parser.add_argument("--learn-objects", type=int, default=32, help="objects per step of the learnability check")
    parser.add_argument("--tokens", type=int, default=32, help="logit positions per object (T)")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--steps", type=int, default=800, help="training steps of the learnability check")
    parser.add_argument("--learn-vocab", type=int, nargs="*", default=[32_000, 128_256],
                        help="vocabularies at which the learnability check runs (it is the slow part)")
    parser.add_argument("--learn-options", nargs="*", default=[o for o in OPTIONS if o != "lm_embed"],
                        choices=OPTIONS, help="options whose learnability is checked (lm_embed needs the full "
                        "[M, T, V] logits every step: slow, off by default)")
    parser.add_argument("--held-out", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--options", nargs="+", default=OPTIONS, choices=OPTIONS)
    parser.add_argument("--lm-width", type=int, default=D_LM, help="d, the synthetic LM's hidden width")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    D_LM = args.lm_width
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
            if vocab in args.learn_vocab and option in args.learn_options:
                learn_task = Task(vocab, args.tokens, seed=1)
                model = build(option, vocab, learn_task.w_out)
                t0 = time.perf_counter()
                row.update(learnability(model, learn_task, args.steps, args.learn_objects, args.held_out, args.lr))
                row["learn_s"] = time.perf_counter() - t0
            rows.append(row)
            print(json.dumps(row), flush=True)
    base = {r["vocab"]: r for r in rows if r["option"] == BASELINE}
    print()
    print(f"M = {args.objects} objects, T = {args.tokens} positions, D = {D}, LM width {D_LM}, {args.threads} "
          f"thread(s), learnability: {args.steps} steps of {args.learn_objects} objects at lr {args.lr}, top-1 among "
          f"{args.held_out} held-out objects (chance {1 / args.held_out:.3f}); ratios against {BASELINE} at the same "
          f"V in this run; load average {os.getloadavg()[0]:.2f}")
    print("| V | option | head parameters | step (ms) | ×" + BASELINE + " | first step's memory (MiB) | ×" + BASELINE
          + " | held-out top-1 | attention entropy step 20 → end (cap / det) | L_DCA (last 50) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["option"] == "old":
            print(f"| {r['vocab']:,} | old (hidden max(V, D)) | {r['params']:,} | not built | | "
                  f"{r['params'] * 16 / 2**30:.1f} GiB with AdamW | | — | | |")
            continue
        b = base.get(r["vocab"])
        t_ratio = f"{r['step_ms'] / b['step_ms']:.2f}" if b else "—"
        m_ratio = f"{r['first_step_mib'] / b['first_step_mib']:.2f}" if b and b["first_step_mib"] > 0 else "—"
        name = r["option"] + (" (default)" if r["option"] == DEFAULT_OPTION else "")
        if "top1" in r:
            learn = (f"{r['top1']:.3f} | {r['entropy_20']:.2f} → {r['entropy']:.2f} / {r['entropy_det']:.2f} | "
                     f"{r['loss']:.2f}")
        else:
            learn = "not run | | "
        print(f"| {r['vocab']:,} | {name} | {r['params']:,} | {r['step_ms']:.1f} | {t_ratio} | "
              f"{r['first_step_mib']:.0f} | {m_ratio} | {learn} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
