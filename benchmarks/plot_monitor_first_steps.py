"""The gradient monitor on the first steps of the demo: λ = 0, MTA as 0.1 shipped it, MTA default, as one PNG.

Runs ``mta-train`` (the reference demo stack, synthetic data) three times for ``--steps`` optimizer steps with
``mta.monitor.every_n_steps=1`` — with ``mta.bla.weight=0 mta.dca.weight=0`` (heads attached, nothing added:
bitwise the baseline's training), with the default MTA weights but BLA's open choices as 0.1 had them
(``mta.bla.input_norm=none mta.bla.init=default``: raw q_ℓ, PyTorch's init), and with the defaults — then reads
the runs' CSV logger ``metrics.csv`` and draws :func:`mta_plugin.metrics.plotting.plot_monitor`. The same data
order, initialisation and seed in every run; only the MTA loss differs.

    python benchmarks/plot_monitor_first_steps.py                      # 40 steps, outputs/monitor_first_steps/
    python benchmarks/plot_monitor_first_steps.py --steps 20 --num-scenes 10 --out /tmp/monitor.png
    python benchmarks/plot_monitor_first_steps.py --experiment paper_regime --num-scenes 100 --skip-old-bla \
        --stage-cache /path/to/sweep/stages    # the paper-like regime on the sweep's own stages

It prints, per group, the means over the steps of ‖λ1·∇BLA‖ / ‖∇task‖, cos(∇MTA, ∇task), and the ratio of
Adam's mean √v (MTA run / λ = 0 run) at the last step, and the mean pre-clip total gradient norm of each run.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from mta_plugin.metrics.plotting import plot_monitor
from mta_plugin.monitor import read_monitor_csv

GROUPS = [
    "model",
    "stack.img_backbone",
    "stack.pts_bbox_head",
    "stack.caption_head.box_proj",
    "stack.caption_head.bev_token_proj",
    "stack.caption_head.visual_blocks.0",
    "stack.caption_head.visual_blocks.3",
    "stack.caption_head.visual_blocks.7",
    "stack.caption_head.llm",
]

TRAIN = "import sys; from mta_plugin.cli.train import main; sys.argv[0] = 'mta-train'; main()"


def run_arm(label: str, extra: list[str], args: argparse.Namespace, workdir: Path) -> Path:
    """One ``mta-train`` run of ``args.steps`` steps with the monitor on every step; returns its run folder."""
    run_dir = workdir / label
    groups = "[" + ",".join(g for g in GROUPS if g != "model") + "]"
    overrides = [
        f"hydra.run.dir={run_dir}",
        f"trainer.max_steps={args.steps}",
        "trainer.log_every_n_steps=1",
        "trainer.enable_progress_bar=false",
        "evaluate.after_fit=false",
        "export.enabled=false",
        "~callbacks.model_checkpoint",
        f"data.generate_if_missing.num_scenes={args.num_scenes}",
        f"seed={args.seed}",
        f"experiment={args.experiment}",
        f"torch_threads={args.threads}",  # also part of stage 1's key: the sweep's stages are reused at its count
        "mta.monitor.every_n_steps=1",
        f"mta.monitor.groups={groups}",
        *extra,
    ]
    env = {**os.environ, "MTA_TEXT_CACHE": str(workdir / "text_cache"),
           "OMP_NUM_THREADS": str(args.threads)}
    if args.stage_cache is not None:  # experiment=paper_regime: reuse a sweep's stage-0 LM and stage-1 detector
        env["MTA_STAGE_CACHE"] = str(args.stage_cache.resolve())
    start = time.perf_counter()
    with open(workdir / f"{label}.log", "w") as log:
        done = subprocess.run([sys.executable, "-c", TRAIN, *overrides], cwd=workdir, env=env, stdout=log,
                              stderr=subprocess.STDOUT, check=False)
    if done.returncode:
        raise SystemExit(f"mta-train ({label}) failed, see {workdir / f'{label}.log'}")
    print(f"{label}: {args.steps} steps in {time.perf_counter() - start:.0f} s ({run_dir})", flush=True)
    return run_dir


def _mean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return statistics.fmean(finite) if finite else math.nan


def summarise(runs: dict[str, list[dict[str, float]]], base: str, mta: str) -> None:
    print(f"--- {mta} against {base}")
    for label, recs in runs.items():
        first = recs[:20]
        print(f"{label}: mean pre-clip total grad norm over steps 0-{len(first) - 1}: "
              f"{_mean([r['grad_total_preclip'] for r in first]):.4g} (model without heads "
              f"{_mean([r['grad_stack_preclip'] for r in first]):.4g})")
    print(f"{'group':40s} {'|BLA|/|task|':>13s} {'|DCA|/|task|':>13s} {'cos(MTA,task)':>14s} {'sqrt(v) ratio':>14s}")
    last_base, last_mta = runs[base][-1], runs[mta][-1]
    for g in GROUPS:
        recs = runs[mta]
        bla = _mean([r.get(f"{g}/grad_bla", math.nan) / r[f"{g}/grad_task"] for r in recs
                     if r.get(f"{g}/grad_task", 0) > 0])
        dca = _mean([r.get(f"{g}/grad_dca", math.nan) / r[f"{g}/grad_task"] for r in recs
                     if r.get(f"{g}/grad_task", 0) > 0])
        cos = _mean([r.get(f"{g}/cos_mta_task", math.nan) for r in recs])
        v_b, v_m = last_base.get(f"{g}/adam_sqrt_v", math.nan), last_mta.get(f"{g}/adam_sqrt_v", math.nan)
        ratio = v_m / v_b if v_b > 0 else math.nan
        print(f"{g:40s} {bla:13.3g} {dca:13.3g} {cos:14.3f} {ratio:14.3g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--num-scenes", type=int, default=10, help="synthetic scenes (4 samples each)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--workdir", type=Path, default=Path("outputs/monitor_first_steps"))
    parser.add_argument("--out", type=Path, default=None, help="PNG (default: <workdir>/monitor_first_steps.png)")
    parser.add_argument("--experiment", default="demo", help="demo or paper_regime (its stages are built or reused)")
    parser.add_argument("--stage-cache", type=Path, default=None,
                        help="stages.cache_dir for paper_regime (default: $MTA_STAGE_CACHE or .cache/mta_stages)")
    parser.add_argument("--skip-old-bla", action="store_true", help="leave out the arm with raw q, default init")
    args = parser.parse_args()
    workdir = args.workdir.resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    base, old, mta = "lambda0", "mta_0.1_bla", "mta_default"
    dirs = {base: run_arm(base, ["mta.bla.weight=0", "mta.dca.weight=0"], args, workdir)}
    if not args.skip_old_bla:
        dirs[old] = run_arm(old, ["mta.bla.input_norm=none", "mta.bla.init=default"], args, workdir)
    dirs[mta] = run_arm(mta, [], args, workdir)
    runs = {label: read_monitor_csv(d) for label, d in dirs.items()}
    out = args.out or workdir / "monitor_first_steps.png"
    title = f"Gradient monitor, first {args.steps} steps of experiment={args.experiment} (seed {args.seed})"
    labels = {base: "λ1 = λ2 = 0 (= baseline)", old: "MTA, BLA with raw q and default init",
              mta: "MTA default (q layer-normed, zero last layer)"}
    fig = plot_monitor({labels[k]: v for k, v in runs.items()}, out, groups=GROUPS, title=title)
    import matplotlib.pyplot as plt

    plt.close(fig)
    for label in runs:
        if label != base:
            summarise(runs, base, label)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
