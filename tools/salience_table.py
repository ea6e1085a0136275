"""Per arm of a positive-control sweep: how strongly the colour stands out in q_ℓ, and whether the captions follow it.

Reads every run's ``results.json`` under a sweep (or a folder of copied runs) for ``colour/probe_variance_share``
(the share of q_ℓ's variance between the colours' means), ``colour/probe_accuracy`` and
``colour/forced_accuracy``. Runs that finished before the share was a readout take it from the rows that
``benchmarks/colour_salience.py --out`` wrote from their checkpoints (``--extra``, matched by the run's folder
name). Prints one markdown row per arm (mean ± std over seeds) and the Spearman correlation of share and forced
accuracy over the runs, without and with the oracle:

    python tools/salience_table.py docs/results/2026-12-24/positive_control_sweep/runs \
        --extra docs/results/2026-12-24/colour_salience_seeds01.json
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

from mta_plugin.cli.compare import mean_std

SHARE, PROBE, FORCED = "colour/probe_variance_share", "colour/probe_accuracy", "colour/forced_accuracy"


def _ranks(values: list[float]) -> list[float]:
    order = sorted(range(len(values)), key=values.__getitem__)
    ranks = [0.0] * len(values)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
            j += 1
        for k in range(i, j + 1):  # ties share the mean of their ranks
            ranks[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def spearman(x: list[float], y: list[float]) -> float:
    """Spearman's rank correlation (ties get their mean rank): Pearson's r of the ranks."""
    if len(x) != len(y) or len(x) < 2:
        raise ValueError(f"spearman needs two sequences of the same length >= 2, got {len(x)} and {len(y)}")
    rx, ry = _ranks(x), _ranks(y)
    mx, my = sum(rx) / len(rx), sum(ry) / len(ry)
    cov = sum((a - mx) * (b - my) for a, b in zip(rx, ry))
    vx, vy = sum((a - mx) ** 2 for a in rx), sum((b - my) ** 2 for b in ry)
    return cov / math.sqrt(vx * vy) if vx > 0 and vy > 0 else math.nan


def _run_name(checkpoint: str) -> str:
    return Path(checkpoint).parent.parent.name  # <run>/checkpoints/last.ckpt


def collect(runs: Path, extra: list[Path] = ()) -> list[dict]:
    """One row per run: arm, seed, share, probe, forced."""
    benchmark = {}
    for path in extra:
        for row in json.loads(Path(path).read_text()):
            benchmark[_run_name(row["checkpoint"])] = row
    rows = []
    for result in sorted(Path(runs).glob("*/results.json")):
        name = result.parent.name
        match = re.fullmatch(r"arm=([^,]+),seed=(\d+)", name)
        if match is None:
            continue
        metrics = json.loads(result.read_text())["metrics"]
        if SHARE in metrics:
            share, probe, forced = metrics[SHARE], metrics[PROBE], metrics[FORCED]
        elif name in benchmark:
            share, probe, forced = (benchmark[name][k] for k in ("share", "probe", "forced"))
        else:
            raise SystemExit(f"{result} holds no {SHARE} and no --extra row names {name}: run "
                             f"benchmarks/colour_salience.py on its checkpoint with --out")
        rows.append({"run": name, "arm": match[1], "seed": int(match[2]), "share": share, "probe": probe,
                     "forced": forced})
    if not rows:
        raise SystemExit(f"no arm=<arm>,seed=<n>/results.json under {runs}")
    return rows


def _mean_std(values: list[float]) -> str:
    mean, std = mean_std(values)
    digits = 4 if mean < 0.2 else 3  # the shares are ~0.01-0.1, accuracies ~0.3-1
    return f"{mean:.{digits}f}" if math.isnan(std) else f"{mean:.{digits}f} ± {std:.{digits}f}"


def table(rows: list[dict], oracle: str = "oracle") -> str:
    lines = ["| arm | runs | share of q_ℓ's variance | probe | forced accuracy |", "|---|---|---|---|---|"]
    for arm in dict.fromkeys(r["arm"] for r in rows):
        mine = [r for r in rows if r["arm"] == arm]
        lines.append(f"| {arm} | {len(mine)} | " + " | ".join(_mean_std([r[k] for r in mine])
                                                         for k in ("share", "probe", "forced")) + " |")
    rest = [r for r in rows if r["arm"] != oracle]

    def rho(subset: list[dict], key: str) -> str:
        if len(subset) < 2:
            return "n/a"
        return f"{spearman([r[key] for r in subset], [r['forced'] for r in subset]):.3f}"

    lines.append("")
    lines.append(f"Spearman(share, forced accuracy): {rho(rest, 'share')} over {len(rest)} runs without the {oracle}, "
                 f"{rho(rows, 'share')} over all {len(rows)}; Spearman(probe, forced accuracy) without the "
                 f"{oracle}: {rho(rest, 'probe')}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, help="a sweep dir, or a folder of arm=<arm>,seed=<n>/results.json")
    parser.add_argument("--extra", type=Path, nargs="*", default=[],
                        help="JSON rows of benchmarks/colour_salience.py --out for runs without the share")
    parser.add_argument("--out", type=Path, default=None, help="also write the per-run rows to this JSON file")
    args = parser.parse_args(argv)
    rows = collect(args.runs, args.extra)
    text = table(rows)
    print(text)
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")
    return text


if __name__ == "__main__":
    main()
