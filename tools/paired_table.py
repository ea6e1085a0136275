"""A compact markdown table of a sweep's paired differences, one row per arm, from ``mta-compare``'s summary.csv.

Each cell is ``diff (p, d_z)``: the mean paired difference arm − baseline, the exact sign-flip p and the effect in
units of the paired differences' spread; the baseline row holds its mean ± std. What the README's positive-control
table is made with:

    mta-compare <sweep> --baseline arm=baseline --criteria docs/positive_control_criteria.yaml --allow-missing
    python tools/paired_table.py <sweep>/summary.csv colour/forced_accuracy colour/probe_accuracy ...
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path


def _num(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def table(path: Path, metrics: list[str], arms: list[str] | None = None) -> str:
    rows = list(csv.DictReader(path.open(newline="")))
    cells = {(r["arm"], r["metric"]): r for r in rows}
    order = list(dict.fromkeys(r["arm"] for r in rows))
    if arms:
        missing = [a for a in arms if a not in order]
        if missing:
            raise SystemExit(f"arms {missing} are not in {path} (its arms: {order})")
        baseline = [a for a in order if any(r["arm"] == a and r["baseline"] == "True" for r in rows)]
        order = baseline + [a for a in arms if a not in baseline]
    unknown = [m for m in metrics if not any(k[1] == m for k in cells)]
    if unknown:
        raise SystemExit(f"metrics {unknown} are not in {path}")
    lines = ["| arm | pairs | " + " | ".join(metrics) + " |", "|---|---|" + "---|" * len(metrics)]
    for arm in order:
        first = next((cells[(arm, m)] for m in metrics if (arm, m) in cells), {})
        out = []
        if first.get("baseline") == "True":
            for m in metrics:
                r = cells[(arm, m)]
                out.append(f"{_num(r['mean']):.3f} ± {_num(r['std']):.3f}")
            lines.append(f"| {arm} (baseline, mean ± std) | {first.get('n', '')} runs | " + " | ".join(out) + " |")
            continue
        for m in metrics:
            r = cells.get((arm, m), {})
            diff, p, dz = _num(r.get("diff_mean", "")), _num(r.get("p_signflip", "")), _num(r.get("d_z", ""))
            out.append("—" if math.isnan(diff) else f"{diff:+.3f} (p {p:.3g}, d_z {dz:+.2f})")
        lines.append(f"| {arm} | {first.get('n_pairs', '')} | " + " | ".join(out) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("summary_csv", type=Path)
    parser.add_argument("metrics", nargs="+")
    parser.add_argument("--arms", nargs="*", help="the arms, in this order (default: the file's)")
    args = parser.parse_args(argv)
    print(table(args.summary_csv, args.metrics, args.arms))


if __name__ == "__main__":
    main()
