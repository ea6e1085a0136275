"""MTA's cost counted, not timed: FLOPs and bytes of one training step with MTA on and off.

One training step of the reference stack (forward, MTA's ``compute``, backward) runs inside
``_ledger.StepLedger``: PyTorch's ``FlopCounterMode`` counts its matrix products, convolutions and
attention by region (the stack; MTA's tap copies, DCA's token mean, DCA's projection through ``W_out``,
the two heads), forward and backward apart, and ``saved_tensors_hooks`` count the bytes each region keeps
for the backward. The same step with MTA detached is counted too: its FLOPs must equal the stack region's
of the step with MTA (checked; printed as ``stack check``).

Scenarios (``--scenario``, several allowed; default: all but the ``llama1b-*`` ones):

* ``demo``, ``paper``: the presets as ``bench_mta_overhead.py`` times them (word-level vocabulary, 320x180
  images, 20 objects of which 8 are captioned); ``paper-32000``, ``paper-128256``: the paper preset with the
  LM's vocabulary resized to V and frozen (adapter-only), as ``bench_mta_overhead.py --vocab V``.
* ``real-V-S``: TOD3Cap's real size: the paper preset's detector and Q-Former (900 queries, 50x50 BEV as
  TOD3Cap's ``bevformer_tiny_stage3.py`` config, 8 blocks of 768), LLaMA-7B with TOD3Cap's adapter (31 layers
  x 10 prompts) on the ``meta`` device (``_meta_llm.py``; bf16, as TOD3Cap keeps its LLaMA in half precision),
  V = 32,000 or 128,256, 800x480 camera images, 8 captioned objects whose captions fill S tokens
  (``max_caption_tokens``): S = 64 (the paper preset's) or 510, i.e. rows of ``<s>`` + 510 + ``</s>`` = 512
  tokens as TOD3Cap pads every caption row (``max_words = 512`` in its dataset); the LM sees 10 visual tokens
  more (the reference stack feeds them as a prefix, TOD3Cap adds them to its adapter prompts).
* ``llama1b-V-S``: the same with Llama-3.2-1B's sizes instead of LLaMA-7B's (the MTA paper's LM).

The memory of a step is its parameters and AdamW moments (resident) plus the peak of the tensors the step
creates, alive at once (activations, gradients, transients; ``_ledger.StepLedger.peak_bytes``); MTA's is its
heads' parameters and moments plus the difference of the two steps' peaks. Attention runs on the math path
here, which keeps the attention probabilities for the backward where a fused kernel keeps none:
``mta_share_conservative`` divides by the stack's memory less every tensor first saved inside an attention
call (more than a fused kernel saves), so it is an upper bound of MTA's share. Not counted on either side:
the allocator's caching and fragmentation and an operation's scratch space. The breakdown ``kept`` says what
each part keeps for the backward (saved tensors; for MTA also what its tap slots hold until the step ends:
nothing since ``MTA.compute`` releases them, ``--keep-tap-slots`` shows the step before).

    python benchmarks/bench_mta_flops.py                         # every default scenario (~25 min on 2 cores)
    python benchmarks/bench_mta_flops.py --scenario demo paper --json flops.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch

try:  # imported from the repository root (the tests: `benchmarks` is a package)
    from benchmarks._ledger import RegionCost, StepLedger, parameter_bytes
    from benchmarks.bench_mta_overhead import CLASSES, MTA_CONFIG, make_batch, resize_vocabulary
except ModuleNotFoundError:  # run as a script: its folder is sys.path[0]
    from _ledger import RegionCost, StepLedger, parameter_bytes
    from bench_mta_overhead import CLASSES, MTA_CONFIG, make_batch, resize_vocabulary

from mta_plugin import MTA  # noqa: E402
from mta_plugin.reference import build_reference_stack  # noqa: E402

MTA_REGIONS = ("mta.taps", "mta.dca.mean", "mta.dca.project", "mta.dca.head", "mta.bla.head", "mta")
"""MTA's regions: tap copies (``call: all``) and the selections of the tapped rows, DCA's masked token mean of
the logits, DCA's projection through the LM's output embedding, the rest of the DCA head (Φ^cls, Φ^box, Φ^cap,
prompts, CLIP loss), the BLA head, and MTA's own code outside them (row masks, the weighted sum)."""

def _meta_llm() -> Any:
    """``_meta_llm`` (imported when a real-size scenario needs it: it imports transformers)."""
    try:
        from benchmarks import _meta_llm as module
    except ModuleNotFoundError:
        import _meta_llm as module
    return module


DEFAULT_SCENARIOS = ("demo", "paper", "paper-32000", "paper-128256", "real-32000-64", "real-128256-64",
                     "real-32000-510", "real-128256-510")
ALL_SCENARIOS = (*DEFAULT_SCENARIOS, "llama1b-128256-64", "llama1b-128256-510")
REAL_TEXT_DIM = 512  # CLIP ViT-B's text embedding: BLA's target width in the tod3cap experiment (hf_clip)


# ---------------------------------------------------------------- building
def long_captions(rows: int, words: int) -> list[str]:
    """``rows`` captions of ``words`` words each (word-level tokens: one id per word)."""
    return [" ".join(f"{CLASSES[(r + j) % len(CLASSES)].split()[0]}{j % 97}" for j in range(words))
            for r in range(rows)]


def scenario_spec(name: str) -> dict[str, Any]:
    """What a scenario name means: preset, vocabulary, caption tokens, image size, real size or not."""
    if name in ("demo", "paper"):
        return {"name": name, "preset": name, "vocab": None, "real": False, "image_size": (320, 180)}
    kind, *rest = name.split("-")
    if kind == "paper" and len(rest) == 1:
        return {"name": name, "preset": "paper", "vocab": int(rest[0]), "real": False, "image_size": (320, 180)}
    if kind in ("real", "llama1b") and len(rest) == 2:
        LLAMA_3_2_1B, REAL_SIZE_IMAGE, REAL_SIZE_LLM = (_meta_llm().LLAMA_3_2_1B, _meta_llm().REAL_SIZE_IMAGE,
                                                        _meta_llm().REAL_SIZE_LLM)

        return {"name": name, "preset": "paper", "vocab": int(rest[0]), "caption_tokens": int(rest[1]),
                "real": True, "image_size": REAL_SIZE_IMAGE,
                "llm_sizes": LLAMA_3_2_1B if kind == "llama1b" else REAL_SIZE_LLM}
    raise SystemExit(f"Expected a scenario among {ALL_SCENARIOS} (or paper-V, real-V-S, llama1b-V-S), got {name!r}")


def build_scenario(spec: dict[str, Any]) -> tuple[torch.nn.Module, MTA, dict[str, Any], list[torch.Tensor]]:
    """Model, attached MTA, one batch, and the parameters that live outside ``model.parameters()``."""
    torch.manual_seed(0)
    batch = make_batch(1, 20, spec["image_size"], "cpu")
    extra: list[torch.Tensor] = []
    config = json.loads(json.dumps(MTA_CONFIG))
    if spec["real"]:
        build_real_size_stack = _meta_llm().build_real_size_stack

        words = spec["caption_tokens"] + 8  # longer than S: every row is truncated to exactly S tokens
        batch["gt_captions"] = [long_captions(len(caps), words) for caps in batch["gt_captions"]]
        corpus = [c for caps in batch["gt_captions"] for c in caps]
        model = build_real_size_stack(spec["vocab"], spec["caption_tokens"], corpus, llm_sizes=spec["llm_sizes"])
        extra = model.caption_head.llm.meta_parameters()
        config["text_encoder"]["dim"] = REAL_TEXT_DIM
        config["bla"]["in_dim"] = model.build_config["qformer_dim"]
        config["dca"].update(num_classes=10, box_dim=10, caption_dim=spec["vocab"])
        mta = MTA.attach(model, config)
    else:
        corpus = [c for caps in batch["gt_captions"] for c in caps]
        model = build_reference_stack(spec["preset"], caption_corpus=corpus)
        if spec["vocab"]:
            resize_vocabulary(model, spec["vocab"], "adapter")
        mta = MTA.attach(model, config, probe=lambda: model.forward_train(batch))
    mta.text(corpus)  # BLA's targets cached, as with `mta.text_cache_dir` (the encoder's forward: text_encoder_flops)
    model.train()
    return model, mta, batch, extra


# ---------------------------------------------------------------- counting
@contextlib.contextmanager
def mta_regions(ledger: StepLedger, mta: MTA) -> Iterator[None]:
    """Put MTA's parts into their own regions for the duration (module functions wrapped, head hooks added)."""
    import mta_plugin.heads.dca as heads_dca
    import mta_plugin.objectives.dca as objectives_dca
    import mta_plugin.taps as taps

    def in_region(name: str, fn: Any) -> Any:
        def wrapped(*args: Any, **kwargs: Any) -> Any:
            with ledger.region(name):
                out = fn(*args, **kwargs)
                ledger.mark(out)
            return out

        return wrapped

    patches = [
        (taps, "_concat_calls", "mta.taps"),
        (objectives_dca, "masked_mean_over_tokens", "mta.dca.mean"),
        (heads_dca, "project_through_output_embedding", "mta.dca.project"),
    ]
    originals = [(module, attr, getattr(module, attr)) for module, attr, _ in patches]
    handles = []
    for name in ("dca", "bla"):
        head = getattr(mta.heads, name, None)
        if head is None:
            continue
        handles += _region_hooks(ledger, head, f"mta.{name}.head")
    try:
        for module, attr, name in patches:
            setattr(module, attr, in_region(name, getattr(module, attr)))
        yield
    finally:
        for module, attr, original in originals:
            setattr(module, attr, original)
        for handle in handles:
            handle.remove()


def _region_hooks(ledger: StepLedger, module: torch.nn.Module, name: str) -> list[Any]:
    """Hooks that count ``module``'s forward under ``name`` and mark its outputs' nodes with it."""
    open_regions: list[Any] = []

    def enter(module: torch.nn.Module, args: Any) -> None:
        open_regions.append(ledger.region(name))
        open_regions[-1].__enter__()

    def leave(module: torch.nn.Module, args: Any, output: Any) -> None:
        ledger.mark(output)
        open_regions.pop().__exit__(None, None, None)

    return [module.register_forward_pre_hook(enter), module.register_forward_hook(leave)]


def tap_slot_tensors(mta: MTA) -> list[torch.Tensor]:
    """The tensors the taps' slots hold now (kept until the step ends: after the backward under Lightning)."""
    held: list[Any] = []
    for tap in mta.taps:
        held += [tap.value, *getattr(tap, "_recent", ()), *getattr(tap, "_every", ())]
    return [t for t in held if isinstance(t, torch.Tensor)]


@dataclass
class StepCount:
    """One counted step: the costs by region, and the most bytes of the step's tensors alive at once."""

    costs: dict[str, RegionCost]
    peak_bytes: int
    peak_region: str

    def __getitem__(self, region: str) -> RegionCost:
        return self.costs[region]

    def get(self, region: str, default: Any = None) -> Any:
        return self.costs.get(region, default)


def count_step(model: torch.nn.Module, mta: MTA, batch: dict[str, Any], with_mta: bool,
               extra_params: list[torch.Tensor], keep_tap_slots: bool = False) -> StepCount:
    """One training step (forward, MTA's compute, backward) in a :class:`StepLedger`: costs by region, peak bytes.

    ``keep_tap_slots``: the taps keep their captures until the step ends, as before ``MTA.compute`` released
    them (to measure what the release saves).
    """
    meta_decoders = [m.decoder_tensors() for m in model.modules() if hasattr(m, "decoder_tensors")]
    not_activations = [*model.parameters(), *model.buffers(), *extra_params, *sum(meta_decoders, [])]
    model.zero_grad(set_to_none=True)
    torch.manual_seed(0)  # the same captioned objects (a random subset of the matched ones) with MTA on and off
    if keep_tap_slots:
        mta.taps.release = lambda: None  # an instance attribute: MTA.compute's release does nothing
    try:
        return _count_step(model, mta, batch, with_mta, not_activations)
    finally:
        mta.taps.__dict__.pop("release", None)


def _count_step(model: torch.nn.Module, mta: MTA, batch: dict[str, Any], with_mta: bool,
                not_activations: list[torch.Tensor]) -> StepCount:
    with StepLedger(exclude=not_activations) as ledger:
        with mta.step() if with_mta else mta.detached():
            out = model.forward_train(batch)
            loss = 10 * out.losses["loss_det"] + out.losses["loss_lm"]
            ledger.mark(loss, "stack")
            if with_mta:
                ledger.mark(tap_slot_tensors(mta), "mta.taps")  # selections made by the hooks (views, copies)
                t = out.caption_targets
                with ledger.region("mta"), mta_regions(ledger, mta):
                    result = mta.compute(captions=t["captions"], query_index=t["query_index"],
                                         caption_mask=t["caption_mask"], valid=t["valid"])
                    ledger.mark(result.loss)
                ledger.keep(tap_slot_tensors(mta), "mta.taps")
                loss = loss + result.loss
            del out
            loss.backward()
    peak = StepCount(ledger.cost(), ledger.peak_bytes, ledger.peak_region)
    model.zero_grad(set_to_none=True)
    return peak


def text_encoder_flops(rows: int, tokens: int) -> dict[str, int]:
    """Forward FLOPs of BLA's text encoders on ``rows`` captions of ``tokens`` tokens, counted on ``meta``.

    The encoder runs when a caption's target is not cached yet (``mta.text_cache_dir`` and the callback's
    ``warm_captions`` fill the cache before training). CLIP ViT-B's text tower (``CLIPTextConfig()``'s defaults:
    width 512, 12 layers, 8 heads, 77 positions, projection 512) and all-MiniLM-L6-v2 (BERT, width 384, 6 layers,
    12 heads, MLP 1536), built from their configs, random weights.
    """
    from transformers import BertConfig, BertModel, CLIPTextConfig, CLIPTextModelWithProjection

    found = {}
    encoders = {
        "clip_vit_b_text": lambda: CLIPTextModelWithProjection(CLIPTextConfig()),
        "minilm_l6": lambda: BertModel(BertConfig(hidden_size=384, num_hidden_layers=6, num_attention_heads=12,
                                                   intermediate_size=1536)),
    }
    for name, make in encoders.items():
        with torch.device("meta"):
            encoder = make().eval()
        ids = torch.zeros(rows, tokens, dtype=torch.long, device="meta")
        with torch.no_grad(), StepLedger() as ledger:
            encoder(input_ids=ids)
        found[name] = sum(c.flops for c in ledger.cost().values())
    return found


# ---------------------------------------------------------------- summarising
def summarise(spec: dict[str, Any], model: torch.nn.Module, mta: MTA, batch: dict[str, Any],
              on: StepCount, off: StepCount, extra: list[torch.Tensor]) -> dict[str, Any]:
    """The scenario's figures: FLOPs and bytes of the stack and of MTA's parts, shares, the stack check.

    Memory of a step = its parameters and AdamW moments (resident) + the peak of the tensors it creates
    (activations, gradients, transients). MTA's = its heads' parameters and moments + (peak on - peak off).
    """
    with mta.detached():
        stack_params = [*model.parameters(), *extra]
    stack_static = parameter_bytes(stack_params)
    heads_static = parameter_bytes(mta.heads.parameters())
    stack = on.get("stack", RegionCost())
    unmarked = on.get("unmarked", RegionCost())
    parts = {name: on[name] for name in MTA_REGIONS if name in on.costs}
    mta_flops = sum(c.flops for c in parts.values()) + unmarked.flops
    off_flops = sum(c.flops for c in off.costs.values())
    stack_bytes = stack_static["params"] + stack_static["adamw"] + off.peak_bytes
    peak_delta = on.peak_bytes - off.peak_bytes
    mta_bytes = heads_static["params"] + heads_static["adamw"] + peak_delta
    llm = model.caption_head.llm
    vocab = llm.get_output_embeddings().weight.shape[0]
    rows, positions = tap_logits_shape(model, batch)
    itemsize = llm.get_output_embeddings().weight.element_size()
    return {
        "scenario": spec["name"],
        "real_size": spec["real"],
        "vocab": vocab,
        "image_size": list(spec["image_size"]),
        "caption_rows": rows,
        "logits_positions": positions,
        "stack_parameters": sum(p.numel() for p in stack_params),
        "stack_trainable": sum(p.numel() for p in stack_params if p.requires_grad),
        "head_parameters": sum(p.numel() for p in mta.heads.parameters()),
        "flops": {
            "stack_forward": stack.forward_flops,
            "stack_backward": stack.backward_flops,
            "stack": stack.flops,
            "mta": mta_flops,
            "mta_parts": {
                name: {"forward": c.forward_flops, "backward": c.backward_flops} for name, c in parts.items()
            },
            "unmarked": unmarked.flops,
            "mta_share": mta_flops / (stack.flops + mta_flops),
            "off_step": off_flops,
            "stack_check_equal": off_flops == stack.flops,
        },
        "bytes": {
            "stack_params": stack_static["params"],
            "stack_adamw": stack_static["adamw"],
            "stack_peak_live": off.peak_bytes,
            "stack_peak_region": off.peak_region,
            "stack": stack_bytes,
            "heads_params": heads_static["params"],
            "heads_adamw": heads_static["adamw"],
            "mta_peak_live": on.peak_bytes,
            "mta_peak_region": on.peak_region,
            "mta_peak_delta": peak_delta,
            "mta": mta_bytes,
            "mta_share": mta_bytes / (stack_bytes + mta_bytes),
            "mta_share_conservative": mta_bytes / (stack_bytes - stack.attention_bytes + mta_bytes),
            "kept": {
                "stack_saved": stack.saved_bytes,
                "stack_saved_in_attention": stack.attention_bytes,
                "mta_parts": {name: {"saved": c.saved_bytes, "kept": c.kept_bytes} for name, c in parts.items()},
                "mta": sum(c.bytes for c in parts.values()) + unmarked.bytes,
            },
            "logits": rows * positions * vocab * itemsize,
            "call_all_copy_per_extra_sample": rows * positions * vocab * itemsize,
        },
    }


def tap_logits_shape(model: torch.nn.Module, batch: dict[str, Any]) -> tuple[int, int]:
    """Rows and positions of the caption logits of this batch (the DCA tap's tensor), from the tokenizer."""
    rows = model.captions_per_sample * len(batch["gt_captions"])
    words = [c for caps in batch["gt_captions"] for c in caps]
    ids = model.tokenizer(words, add_special_tokens=False)["input_ids"]
    longest = min(max(len(i) for i in ids), model.max_caption_tokens)
    return rows, model.caption_head.num_visual_tokens + longest + 2


def run_scenario(name: str, keep_tap_slots: bool = False) -> dict[str, Any]:
    """One scenario's figures (built, counted with MTA on and off, summarised) in this process."""
    spec = scenario_spec(name)
    start = time.process_time()
    model, mta, batch, extra = build_scenario(spec)
    on = count_step(model, mta, batch, True, extra, keep_tap_slots)
    off = count_step(model, mta, batch, False, extra)
    figures = summarise(spec, model, mta, batch, on, off, extra)
    figures["cpu_seconds"] = time.process_time() - start
    return figures


def run(names: list[str], keep_tap_slots: bool = False, threads: int = 2) -> dict[str, Any]:
    """Every scenario of ``names``, each in a process of its own (nothing of one scenario's models, hooks or
    memory is left in the next: the peak of a paper-preset step counted after other scenarios in one process came
    out one logits tensor higher), and the text encoders' forward FLOPs."""
    results: dict[str, Any] = {"torch": torch.__version__, "threads": threads, "keep_tap_slots": keep_tap_slots,
                               "scenarios": []}
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "scenario.json")
            cmd = [sys.executable, os.path.abspath(__file__), "--one-scenario", name, "--json", out,
                   "--threads", str(threads), *(["--keep-tap-slots"] if keep_tap_slots else [])]
            subprocess.run(cmd, check=True)
            with open(out) as f:
                figures = json.load(f)
        results["scenarios"].append(figures)
        print(line(figures), flush=True)
    results["text_encoder_forward_flops_8x77"] = text_encoder_flops(8, 77)
    return results


def _g(value: float) -> str:
    return f"{value / 1e9:,.1f} G" if value >= 1e8 else f"{value / 1e6:,.2f} M"


def _mib(value: float) -> str:
    return f"{value / 2**20:,.1f} MiB"


def line(f: dict[str, Any]) -> str:
    fl, by = f["flops"], f["bytes"]
    return (
        f"{f['scenario']:>16}: V {f['vocab']:,}, logits [{f['caption_rows']}, {f['logits_positions']}, V]; "
        f"FLOPs stack {_g(fl['stack'])} (fwd {_g(fl['stack_forward'])}), MTA {_g(fl['mta'])} = "
        f"{100 * fl['mta_share']:.4f} % (stack check {'equal' if fl['stack_check_equal'] else 'DIFFERS'}); "
        f"memory stack {_mib(by['stack'])}, MTA {_mib(by['mta'])} = {100 * by['mta_share']:.3f} % "
        f"(<= {100 * by['mta_share_conservative']:.3f} %)"
    )


def markdown(results: dict[str, Any]) -> str:
    """The results as two Markdown tables: FLOPs and memory per scenario, and MTA's FLOPs by part."""
    lines = [
        "| scenario | logits [M, T, V] | stack FLOPs (fwd + bwd) | MTA FLOPs | MTA share | stack memory | "
        "MTA memory | MTA share (upper bound) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for f in results["scenarios"]:
        fl, by = f["flops"], f["bytes"]
        lines.append(
            f"| `{f['scenario']}` | [{f['caption_rows']}, {f['logits_positions']}, {f['vocab']:,}] | "
            f"{_g(fl['stack'])} ({_g(fl['stack_forward'])} + {_g(fl['stack_backward'])}) | {_g(fl['mta'])} | "
            f"{100 * fl['mta_share']:.4f} % | {_mib(by['stack'])} | {_mib(by['mta'])} | "
            f"{100 * by['mta_share']:.3f} % ({100 * by['mta_share_conservative']:.3f} %) |"
        )
    lines += ["", "| scenario | DCA token mean | DCA projection through W_out | DCA head | BLA head | "
              "heads' parameters + AdamW | peak on - off | kept by the tap slots |",
              "|---|---|---|---|---|---|---|---|"]
    for f in results["scenarios"]:
        parts, by = f["flops"]["mta_parts"], f["bytes"]

        def cell(name: str, parts: dict = parts) -> str:
            return _g(sum(parts.get(name, {}).values()))

        kept = by["kept"]["mta_parts"].get("mta.taps", {}).get("kept", 0)
        lines.append(
            f"| `{f['scenario']}` | {cell('mta.dca.mean')} | {cell('mta.dca.project')} | {cell('mta.dca.head')} | "
            f"{cell('mta.bla.head')} | {_mib(by['heads_params'] + by['heads_adamw'])} | "
            f"{_mib(by['mta_peak_delta'])} | {_mib(kept)} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", nargs="+", default=list(DEFAULT_SCENARIOS),
                        help=f"among {ALL_SCENARIOS} (or paper-V, real-V-S)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--keep-tap-slots", action="store_true",
                        help="the taps keep their captures through the backward (before MTA.compute released them)")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    parser.add_argument("--render", default=None, metavar="JSON", help="print the tables of a results file and exit")
    parser.add_argument("--one-scenario", default=None, help=argparse.SUPPRESS)  # a child of `run`
    args = parser.parse_args()
    if args.render:
        with open(args.render) as f:
            return print(markdown(json.load(f)))
    torch.set_num_threads(args.threads)
    if args.one_scenario:
        with open(args.json, "w") as f:
            json.dump(run_scenario(args.one_scenario, args.keep_tap_slots), f)
        return None
    results = run(args.scenario, args.keep_tap_slots, args.threads)
    print("text encoders' forward on 8 captions x 77 tokens (targets not cached): "
          + ", ".join(f"{k} {_g(v)}" for k, v in results["text_encoder_forward_flops_8x77"].items()))
    print(markdown(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
