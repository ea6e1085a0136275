"""MTA's cost: training-step time and peak memory with MTA on vs off, and inference detached vs bare.

One model, one batch, interleaved repetitions (off, on, on, off, ...), so drift of the machine hits
both sides alike. "off" is the same model inside ``mta.detached()`` (no hooks, no heads), so the
weights and the batch are identical; text embeddings are cached before timing, as in a real run
with ``mta.text_cache_dir``.

    python benchmarks/bench_mta_overhead.py                 # paper dimensions on CPU (slow: ~3 s/step)
    python benchmarks/bench_mta_overhead.py --preset demo --reps 20
    python benchmarks/bench_mta_overhead.py --device cuda   # peak memory from the CUDA allocator
    python benchmarks/bench_mta_overhead.py --vocab 128256  # the LM at Llama 3's vocabulary (frozen, adapter-only)

``--vocab V`` gives the stack's LM a real vocabulary (32,000 LLaMA-7B, 92,544 InternLM2, 128,256 Llama 3.x):
its token embeddings and ``lm_head`` are resized to V rows and frozen with the rest of the LM, as in the paper
(only the LLaMA-Adapter trains), so the caption logits DCA reads are ``[M, T, V]``.

Paper dimensions (preset ``paper``): 900 queries, 6 decoder layers, 256-d, 50x50 BEV, 8 Q-Former
blocks of 768 / 16 heads, 8 captioned objects per sample. Peak memory on CPU is the peak RSS of a
child process per mode during two training steps after a warm-up step (the kernel's VmHWM, reset through
``/proc/self/clear_refs``; the CPU allocator has no per-step peak counter), ``--mem-pairs`` interleaved
pairs of children; the "off" child is the stack built without MTA heads. On a machine shared with other
work, the process CPU-time ratio is the figure to read (wall time moves with the other processes), and
``--threads 1`` keeps OpenMP's spinning threads out of the CPU time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from typing import Any

import torch

from mta_plugin import MTA, compare_to_bare
from mta_plugin.reference import build_reference_stack
from mta_plugin.reference.lit import probe_batch
from mta_plugin.reference.llm import set_llm_trainable

MTA_CONFIG = {
    "bla": {"tap": {"module": "caption_head.visual_blocks.{layer_index}", "select": "[:, 0]"}, "layer": 4},
    "dca": {
        "cls_tap": {"module": "pts_bbox_head", "select": "['all_cls_scores'][-1]"},
        "box_tap": {"module": "pts_bbox_head", "select": "['all_bbox_preds'][-1]"},
        "caption_tap": {"module": "caption_head.llm", "select": ".logits"},
    },
    "text_encoder": {"kind": "hashing", "dim": 384},
}

CLASSES = ["car", "truck", "bus", "pedestrian", "barrier", "traffic cone", "bicycle", "trailer"]


def make_batch(batch_size: int, objects: int, image_size: tuple[int, int], device: str) -> dict[str, Any]:
    g = torch.Generator().manual_seed(0)
    base = probe_batch("cpu", image_size)
    batch = {k: v for k, v in base.items()}
    batch["images"] = torch.rand(batch_size, 6, 3, image_size[1], image_size[0], generator=g)
    batch["intrinsics"] = base["intrinsics"].expand(batch_size, 6, 3, 3).clone()
    batch["cam2ego"] = base["cam2ego"].expand(batch_size, 6, 4, 4).clone()
    boxes, labels, caps = [], [], []
    for _ in range(batch_size):
        xy = (torch.rand(objects, 2, generator=g) - 0.5) * 80
        b = torch.cat(
            [
                xy,
                torch.zeros(objects, 1),
                torch.rand(objects, 3, generator=g) * 3 + 0.5,
                torch.rand(objects, 1, generator=g) * 6 - 3,
                torch.zeros(objects, 2),
            ],
            dim=1,
        )
        boxes.append(b)
        labels.append(torch.randint(0, 10, (objects,), generator=g))
        caps.append([f"a {CLASSES[i % 8]} about {int(x.norm())} meters away" for i, x in enumerate(xy)])
    batch.update(
        gt_boxes=boxes,
        gt_labels=labels,
        gt_captions=caps,
        gt_attributes=[torch.full((objects,), -1) for _ in range(batch_size)],
        gt_num_pts=[torch.ones(objects, dtype=torch.long) for _ in range(batch_size)],
        sample_tokens=[f"s{i}" for i in range(batch_size)],
        scene_meta=[base["scene_meta"][0]] * batch_size,
    )
    return _to(batch, device)


def _to(batch: dict[str, Any], device: str) -> dict[str, Any]:
    from mta_plugin.reference.evaluation import _to_device

    return _to_device(batch, torch.device(device))


def resize_vocabulary(model: torch.nn.Module, vocab: int, trainable: str) -> None:
    """Give the stack's LM a real vocabulary of ``vocab`` rows (the word-level ids stay valid)."""
    llm = model.caption_head.llm
    base = llm.get_base_model()
    if vocab < base.get_input_embeddings().weight.shape[0]:
        raise SystemExit(f"--vocab {vocab} is smaller than the tokenizer's vocabulary")
    base.resize_token_embeddings(vocab, mean_resizing=False)
    set_llm_trainable(llm, trainable)


def build(args: argparse.Namespace) -> tuple[torch.nn.Module, MTA, dict[str, Any]]:
    torch.manual_seed(0)
    batch = make_batch(args.batch_size, args.objects, tuple(args.image_size), args.device)
    corpus = [c for caps in batch["gt_captions"] for c in caps]
    overrides = {"llm_trainable": args.llm_trainable} if args.llm_trainable else {}
    model = build_reference_stack(args.preset, caption_corpus=corpus, **overrides)
    if args.vocab:
        resize_vocabulary(model, args.vocab, args.llm_trainable or "adapter")
    model = model.to(args.device)
    mta = MTA.attach(model, MTA_CONFIG, probe=lambda: model.forward_train(batch))
    mta.text(corpus)  # warm the caption-embedding memo: BLA targets are cached in a real run
    return model, mta, batch


def train_step(
    model: torch.nn.Module, mta: MTA | None, batch: dict[str, Any], opt: torch.optim.Optimizer, with_mta: bool
) -> None:
    opt.zero_grad(set_to_none=True)
    if with_mta:
        with mta.step():
            out = model.forward_train(batch)
            t = out.caption_targets
            loss = (
                10 * out.losses["loss_det"]
                + out.losses["loss_lm"]
                + mta.compute(
                    captions=t["captions"],
                    query_index=t["query_index"],
                    caption_mask=t["caption_mask"],
                    valid=t["valid"],
                ).loss
            )
    else:
        with mta.detached() if mta is not None else contextlib.nullcontext():
            out = model.forward_train(batch)
            loss = 10 * out.losses["loss_det"] + out.losses["loss_lm"]
    loss.backward()
    opt.step()


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _paired(times: dict[Any, list[float]], num: Any, den: Any) -> dict[str, float]:
    """Median and spread of the per-repetition ratios ``num / den`` (each pair ran back to back)."""
    ratios = sorted(a / b for a, b in zip(times[num], times[den]))
    q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else [ratios[0]] * 3
    return {"median": statistics.median(ratios), "q1": q[0], "q3": q[2], "min": ratios[0], "max": ratios[-1]}


def sizes(model: torch.nn.Module, mta: MTA) -> dict[str, int]:
    with mta.detached():
        stack = sum(p.numel() for p in model.parameters())
        trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    dca = mta.heads.dca
    return {
        "stack_params": stack,
        "stack_trainable": trainable,
        "head_params": sum(p.numel() for p in mta.heads.parameters()),
        "cap_proj_params": sum(p.numel() for p in dca.cap_proj.parameters()) if dca is not None else 0,
        "vocab": dca.caption_dim if dca is not None else 0,
    }


def time_training(args: argparse.Namespace) -> dict[str, Any]:
    model, mta, batch = build(args)
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    for mode in (False, True):  # warm-up both paths
        train_step(model, mta, batch, opt, mode)
    wall: dict[bool, list[float]] = {False: [], True: []}
    cpu: dict[bool, list[float]] = {False: [], True: []}
    for rep in range(args.reps):
        order = (False, True) if rep % 2 == 0 else (True, False)
        for mode in order:
            _sync(args.device)
            t0, c0 = time.perf_counter(), time.process_time()
            train_step(model, mta, batch, opt, mode)
            _sync(args.device)
            wall[mode].append(time.perf_counter() - t0)
            cpu[mode].append(time.process_time() - c0)
    off, on = statistics.median(wall[False]), statistics.median(wall[True])
    return {
        "train_step_s_off": off,
        "train_step_s_on": on,
        "train_ratio_on_off": on / off,
        "train_ratio_paired": _paired(wall, True, False),
        # CPU time of this process: less sensitive than wall time to other processes on a shared machine
        "train_cpu_s_off": statistics.median(cpu[False]),
        "train_cpu_s_on": statistics.median(cpu[True]),
        "train_cpu_ratio_on_off": statistics.median(cpu[True]) / statistics.median(cpu[False]),
        "train_cpu_ratio_paired": _paired(cpu, True, False),
        "sizes": sizes(model, mta),
        "train_step_s_off_all": wall[False],
        "train_step_s_on_all": wall[True],
        "train_cpu_s_off_all": cpu[False],
        "train_cpu_s_on_all": cpu[True],
    }


def time_inference(args: argparse.Namespace) -> dict[str, Any]:
    import copy

    model, mta, batch = build(args)
    with mta.detached():
        bare = copy.deepcopy(model)
    model.eval(), bare.eval()
    inputs = (batch["images"][:1], batch["intrinsics"][:1], batch["cam2ego"][:1])
    report = compare_to_bare(model, bare, inputs)
    times: dict[str, list[float]] = {"bare": [], "detached": [], "attached_idle": []}
    cpu: dict[str, list[float]] = {k: [] for k in times}

    def run(name: str) -> None:
        _sync(args.device)
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.no_grad():
            if name == "bare":
                bare(*inputs)
            elif name == "detached":
                with mta.detached():
                    model(*inputs)
            else:
                model(*inputs)  # hooks registered but not armed (validation-time cost)
        _sync(args.device)
        times[name].append(time.perf_counter() - t0)
        cpu[name].append(time.process_time() - c0)

    for name in times:
        run(name)
    for rep in range(args.reps * 2):
        names = list(times) if rep % 2 == 0 else list(reversed(times))
        for name in names:
            run(name)
    med = {k: statistics.median(v[1:]) for k, v in times.items()}
    med_cpu = {k: statistics.median(v[1:]) for k, v in cpu.items()}
    return {
        "infer_s_bare": med["bare"],
        "infer_s_detached": med["detached"],
        "infer_s_attached_idle": med["attached_idle"],
        "infer_ratio_detached_bare": med["detached"] / med["bare"],
        "infer_ratio_attached_idle_bare": med["attached_idle"] / med["bare"],
        "infer_ratio_paired": _paired({k: v[1:] for k, v in times.items()}, "detached", "bare"),
        "infer_cpu_ratio_detached_bare": med_cpu["detached"] / med_cpu["bare"],
        "infer_cpu_ratio_attached_idle_bare": med_cpu["attached_idle"] / med_cpu["bare"],
        "export": report.as_dict(),
    }


def peak_memory_pairs(args: argparse.Namespace) -> dict[str, Any]:
    """Peak memory MTA on vs off: ``--mem-pairs`` interleaved pairs of measurements (children on the CPU).

    Returns the medians (MiB) of each mode and the median and quartiles of the paired ratios on / off.
    """
    peaks: dict[bool, list[float]] = {False: [], True: []}
    for pair in range(args.mem_pairs):
        for mode in ((False, True) if pair % 2 == 0 else (True, False)):
            peaks[mode].append(peak_memory(args, mode))
    return {
        "peak_mem_mib_off": statistics.median(peaks[False]),
        "peak_mem_mib_on": statistics.median(peaks[True]),
        "peak_mem_ratio_paired": _paired(peaks, True, False),
        "peak_mem_mib_off_all": peaks[False],
        "peak_mem_mib_on_all": peaks[True],
    }


def peak_memory(args: argparse.Namespace, with_mta: bool) -> float:
    """Peak memory of training steps in one mode: CUDA allocator peak, or a child process's peak RSS (MiB)."""
    if args.device.startswith("cuda"):
        model, mta, batch = build(args)
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
        train_step(model, mta, batch, opt, with_mta)
        torch.cuda.reset_peak_memory_stats()
        for _ in range(2):
            train_step(model, mta, batch, opt, with_mta)
        return torch.cuda.max_memory_allocated() / 2**20
    cmd = [sys.executable, __file__, "--child-mode", "on" if with_mta else "off", *args.argv]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return float(json.loads(out.strip().splitlines()[-1])["peak_rss_mib"])


def child(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    model, mta, batch = build(args)
    if args.child_mode == "off":  # the bare stack: no head parameters in memory at all
        mta.remove()
        mta = None
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    train_step(model, mta, batch, opt, args.child_mode == "on")  # optimizer state now exists
    reset = _reset_peak_rss()  # measure the training steps' peak, not the build's
    for _ in range(2):
        train_step(model, mta, batch, opt, args.child_mode == "on")
    peak = _peak_rss_mib(reset)
    print(json.dumps({"peak_rss_mib": peak, "peak_of": "training steps" if reset else "process lifetime"}))


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS counter (VmHWM) of this process; False where the kernel does not allow it."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mib(after_reset: bool) -> float:
    if after_reset:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="paper", choices=["demo", "paper"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--objects", type=int, default=20, help="GT objects per sample (8 are captioned)")
    parser.add_argument("--image-size", type=int, nargs=2, default=[320, 180], metavar=("W", "H"))
    parser.add_argument("--reps", type=int, default=6)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--vocab", type=int, default=None, help="LM vocabulary size (default: the word-level one)")
    parser.add_argument(
        "--llm-trainable", choices=["adapter", "adapter+vocab"], default=None,
        help="what of the LM trains (default: the preset's; 'adapter' with --vocab, as the paper)",
    )
    parser.add_argument("--training-only", action="store_true",
                        help="time the training step only (no inference, export or peak-memory children)")
    parser.add_argument("--mem-pairs", type=int, default=3,
                        help="interleaved pairs of peak-memory measurements (one child process per mode and pair)")
    parser.add_argument("--child-mode", choices=["on", "off"], default=None, help=argparse.SUPPRESS)
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()
    args.argv = sys.argv[1:]
    if args.child_mode:
        return child(args)
    torch.set_num_threads(args.threads)
    result: dict[str, Any] = {
        "preset": args.preset,
        "vocab": args.vocab,
        "device": args.device,
        "batch_size": args.batch_size,
        "image_size": args.image_size,
        "reps": args.reps,
        "threads": args.threads,
        "torch": torch.__version__,
        "loadavg_1min_start": os.getloadavg()[0],
    }
    result.update(time_training(args))
    if not args.training_only:
        result.update(time_inference(args))
        result.update(peak_memory_pairs(args))
        result["peak_mem_ratio_on_off"] = result["peak_mem_mib_on"] / result["peak_mem_mib_off"]
    report(args, result)
    result["loadavg_1min_end"] = os.getloadavg()[0]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


def report(args: argparse.Namespace, result: dict[str, Any]) -> None:
    """Print the results: sizes, training step, and unless ``--training-only`` peak memory, inference, export."""
    tp, cp = result["train_ratio_paired"], result["train_cpu_ratio_paired"]
    sizes = result["sizes"]
    print(
        f"parameters     stack {sizes['stack_params']:,} ({sizes['stack_trainable']:,} trainable), MTA heads "
        f"{sizes['head_params']:,} (Φ^cap {sizes['cap_proj_params']:,}); LM vocabulary {sizes['vocab']:,}"
    )
    print(
        f"training step  CPU time off {result['train_cpu_s_off'] * 1e3:9.1f} ms   "
        f"on {result['train_cpu_s_on'] * 1e3:9.1f} ms   ratio on/off (paired reps: median {cp['median']:.3f}, "
        f"IQR {cp['q1']:.3f}..{cp['q3']:.3f});"
        f" wall off {result['train_step_s_off'] * 1e3:.1f} ms, on {result['train_step_s_on'] * 1e3:.1f} ms,"
        f" paired median {tp['median']:.3f}, IQR {tp['q1']:.3f}..{tp['q3']:.3f}"
    )
    print(f"load average: {result['loadavg_1min_start']:.2f} at the start, {os.getloadavg()[0]:.2f} at the end "
          f"(1 min), {args.threads} torch threads")
    if args.training_only:
        return
    mem_off, mem_on, mp = result["peak_mem_mib_off"], result["peak_mem_mib_on"], result["peak_mem_ratio_paired"]
    ip = result["infer_ratio_paired"]
    print(
        f"peak memory    off {mem_off:9.1f} MiB  on {mem_on:9.1f} MiB  ratio on/off (paired, {args.mem_pairs} pairs:"
        f" median {mp['median']:.3f}, IQR {mp['q1']:.3f}..{mp['q3']:.3f})"
    )
    print(
        f"inference      bare {result['infer_s_bare'] * 1e3:8.1f} ms   "
        f"detached {result['infer_s_detached'] * 1e3:8.1f} ms"
        f"   ratio {result['infer_ratio_detached_bare']:.3f}   (paired reps: median {ip['median']:.3f},"
        f" IQR {ip['q1']:.3f}..{ip['q3']:.3f}; CPU time ratio {result['infer_cpu_ratio_detached_bare']:.3f};"
        f" attached with idle hooks: {result['infer_ratio_attached_idle_bare']:.3f})"
    )
    print(
        f"export         graph identical {result['export']['graph_identical']}, outputs bitwise equal "
        f"{result['export']['outputs_bitwise_equal']}, params {result['export']['num_parameters']:,} vs "
        f"{result['export']['bare_num_parameters']:,}"
    )


if __name__ == "__main__":
    main()
