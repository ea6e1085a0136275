"""The gradient monitor's cost: training-step time with ``mta.monitor`` on every step vs off, in one process.

One model (the reference stack with MTA attached, BLA + DCA), one batch, AdamW, gradient clipping as in the
demo (35); repetitions interleaved (off, on, on, off, ...) so drift of the machine hits both sides alike. "on"
runs :class:`~mta_plugin.monitor.GradientMonitor` on every step through its plain-PyTorch entry
(``before_backward`` → ``backward`` → ``after_backward`` → clip → ``step``), as the Lightning callback does.
Reported: the median of the per-pair wall-time ratios on / off (with quartiles), the median step times, and
the CPU-time ratio.

    python benchmarks/bench_monitor.py                       # demo preset, 1 thread, 20 pairs
    python benchmarks/bench_monitor.py --preset paper --reps 6
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from mta_plugin import MTA
from mta_plugin.monitor import GradientMonitor
from mta_plugin.reference import build_reference_stack

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mta_overhead import MTA_CONFIG, make_batch  # noqa: E402


def train_step(model: torch.nn.Module, mta: MTA, batch: dict[str, Any], opt: torch.optim.Optimizer,
               monitor: GradientMonitor | None, step: int) -> None:
    opt.zero_grad(set_to_none=True)
    with mta.step():
        out = model.forward_train(batch)
        t = out.caption_targets
        aligned = mta.compute(captions=t["captions"], query_index=t["query_index"], caption_mask=t["caption_mask"],
                              valid=t["valid"])
        loss = 10 * out.losses["loss_det"] + out.losses["loss_lm"] + aligned.loss
        if monitor is not None:
            monitor.before_backward(step, aligned)
        loss.backward()
    if monitor is not None:
        monitor.after_backward(step, opt)
    torch.nn.utils.clip_grad_norm_([p for p in model.parameters() if p.requires_grad], 35.0)
    opt.step()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="demo", choices=["demo", "paper"])
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--objects", type=int, default=10, help="GT objects per sample")
    parser.add_argument("--image-size", type=int, nargs=2, default=[160, 90], metavar=("W", "H"))
    parser.add_argument("--reps", type=int, default=20, help="interleaved (off, on) pairs")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    batch = make_batch(args.batch_size, args.objects, tuple(args.image_size), "cpu")
    corpus = [c for caps in batch["gt_captions"] for c in caps]
    model = build_reference_stack(args.preset, caption_corpus=corpus)
    mta = MTA.attach(model, MTA_CONFIG, probe=lambda: model.forward_train(batch))
    mta.text(corpus)  # BLA targets cached, as with mta.text_cache_dir in a real run
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    monitor = GradientMonitor.from_controller(mta, every_n_steps=1)
    for step, mode in enumerate((None, monitor)):  # warm-up both paths
        train_step(model, mta, batch, opt, mode, step)
    wall: dict[bool, list[float]] = {False: [], True: []}
    cpu: dict[bool, list[float]] = {False: [], True: []}
    step = 2
    for rep in range(args.reps):
        for on in ((False, True) if rep % 2 == 0 else (True, False)):
            t0, c0 = time.perf_counter(), time.process_time()
            train_step(model, mta, batch, opt, monitor if on else None, step)
            wall[on].append(time.perf_counter() - t0)
            cpu[on].append(time.process_time() - c0)
            step += 1
    ratios = sorted(a / b for a, b in zip(wall[True], wall[False]))
    q = statistics.quantiles(ratios, n=4)
    record = monitor.history[-1]
    result = {
        "preset": args.preset, "threads": args.threads, "reps": args.reps,
        "trainable_params": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "groups": len(monitor.groups or {}),
        "step_s_off": statistics.median(wall[False]), "step_s_on": statistics.median(wall[True]),
        "ratio_on_off_median": statistics.median(ratios), "ratio_q1": q[0], "ratio_q3": q[2],
        "cpu_ratio_on_off": sum(cpu[True]) / sum(cpu[False]),
        "last_record_model_grad_task": record["model/grad_task"],
    }
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
