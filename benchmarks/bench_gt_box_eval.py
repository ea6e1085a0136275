"""What ``evaluate.gt_box_captions`` costs: ``evaluate_module`` on a checkpoint's val split, with and without it.

Runs the two settings alternately (``--repeats`` times each) in one process on the same loader and prints each
wall time and this process's CPU time (one thread: the CPU time is what a busy machine does not inflate), their
medians and the GT-box metrics::

    PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/bench_gt_box_eval.py \
        outputs/demo/<run>/checkpoints/last.ckpt --repeats 2 [--max-objects 8]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--max-objects", type=int, default=None, help="evaluate.gt_box_max_objects")
    args = parser.parse_args()

    from omegaconf import OmegaConf

    from mta_plugin.cli._common import build_datamodule
    from mta_plugin.cli._load import load_checkpoint_file, load_reference_module
    from mta_plugin.cli._stored import data_config
    from mta_plugin.reference.evaluation import evaluate_module

    torch.set_num_threads(1)
    payload = load_checkpoint_file(args.checkpoint)
    module = load_reference_module(args.checkpoint, payload=payload)
    command = OmegaConf.create({"data": {}})  # the data settings come from the checkpoint's run
    dm = build_datamodule(data_config(command, args.checkpoint, payload, []), "validate")
    loader = dm.val_dataloader()
    times: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    gt_metrics: dict[str, float] = {}
    for _ in range(args.repeats):
        for enabled in (False, True):
            module.metrics_cfg.update(gt_box_captions=enabled, gt_box_max_objects=args.max_objects)
            wall, cpu = time.perf_counter(), time.process_time()
            metrics = evaluate_module(module, loader, keep_samples=0, progress=False).metrics
            times[enabled].append((time.perf_counter() - wall, time.process_time() - cpu))
            gt_metrics = {k: v for k, v in metrics.items() if k.startswith("GT-")} or gt_metrics
            print(f"gt_box_captions={enabled}: wall {times[enabled][-1][0]:.1f} s, cpu {times[enabled][-1][1]:.1f} s",
                  flush=True)
    for k, what in enumerate(("wall", "cpu")):
        off, on = (statistics.median(t[k] for t in times[flag]) for flag in (False, True))
        print(f"{what}: median off {off:.1f} s, on {on:.1f} s, added {on - off:.1f} s ({100 * (on - off) / off:.0f} %)")
    print({k: round(v, 4) for k, v in gt_metrics.items()})


if __name__ == "__main__":
    main()
