"""``mta-compare <sweep dir>``: per-arm mean ± std, paired differences, exact paired tests and success criteria.

Reads every run of a Hydra multirun directory (``<sweep>/<n>/results.json`` written by ``mta-train``)
and its overrides (``results.json["overrides"]``, else ``<run>/.hydra/overrides.yaml``). Runs are
grouped into *arms* by the overrides that differ between runs, except the pairing key (``seed``);
runs of different arms with the same seed are *pairs*. Writes into the sweep directory (or ``--out``):

* ``summary.csv`` — one row per (arm, metric): ``n``, ``mean``, ``std`` (sample std, ddof = 1), and
  for every arm but the baseline the paired difference ``arm − baseline``: ``n_pairs``, ``diff_mean``,
  ``ci_low``, ``ci_high`` (bootstrap), ``effect_over_noise`` (diff / the baseline's std over seeds), and the
  paired tests of :mod:`mta_plugin.cli._paired`: ``sd_diff``, ``t_low``/``t_high`` (95 % t-interval),
  ``p_signflip`` (exact two-sided sign-flip p; ``p_exact`` false when n > 20 made it a Monte Carlo),
  ``p_floor`` (its smallest possible value, 2/2^n), ``d_z`` (diff / sd of the differences),
  ``n_positive``/``n_negative`` (pairs > 0 / < 0), ``mde_dz``/``mde_diff`` (the effect a paired t-test with these
  many pairs detects with 80 % power at α = 0.05, noncentral t; in d_z and in the metric's units);
* ``summary.md`` — the same as tables, plus the success criteria (``--criteria``) with PASS / FAIL per rule;
* ``summary.png`` — per metric, the arms' means with ± std bars and each seed's value, and below them
  the paired differences with their intervals.

The interval is a percentile bootstrap of the mean paired difference: ``--resamples`` (default
10,000) resamples of the seeds with replacement, a fixed generator seed (``--bootstrap-seed``, default
0, numpy ``default_rng``), the 2.5th and 97.5th percentiles (numpy's linear interpolation). With 3
seeds the interval is wide and coarse (only 10 distinct resample means exist): it says how little
3 seeds can show, which is the point. The percentile bootstrap undercovers at few seeds (~85 % at n = 5);
read the t-interval and the exact sign-flip p beside it.

Metric keys may hold ``/`` (``colour/accuracy``, ``coherence/class``). Differences are always ``arm − baseline``
in the metric's units; metrics where lower is better (NLL, perplexity, the nuScenes error metrics, see
:func:`lower_is_better`) are marked ``↓`` in the tables, so a negative difference there is a gain.

``--criteria <file.yaml>`` checks thresholds written before the sweep's results (schema:
:mod:`mta_plugin.cli._criteria`) and prints PASS / FAIL per rule with its numbers. Run folders that a resumed
sweep moved aside (``<run>.interrupted-<time>``, see :mod:`mta_plugin.cli._resume`) are ignored and counted.

Example:
    mta-train -m experiment=compare hydra.sweep.dir=multirun/compare
    mta-compare multirun/compare
    mta-compare multirun/positive_control --criteria criteria.yaml \\
        --metrics colour/accuracy colour/nll GT-CIDEr
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mta_plugin._fileio import atomic_open
from mta_plugin.cli._paired import MAX_EXACT_PAIRS, MONTE_CARLO_PATTERNS, MONTE_CARLO_SEED, paired_stats
from mta_plugin.cli._resume import is_set_aside
from mta_plugin.errors import DataFormatError, MTAError, MTAWarning

METRICS = ("mAP", "NDS", "CIDEr@0.25", "CIDEr@0.5", "BLEU-4@0.5", "mAP/rare", "GT-CIDEr", "GT-BLEU-4", "GT-ROUGE-L",
           "GT-NLL", "coherence/class", "coherence/direction", "coherence/distance")
RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
PAIR_KEY = "seed"


@dataclass
class Run:
    """One run of the sweep: where it is, its overrides (``key -> value``) and its metrics."""

    path: Path
    overrides: dict[str, str]
    metrics: dict[str, float]
    mta_enabled: bool | None
    torch_threads: int | None = None
    without_value: frozenset[str] = frozenset()  # metrics the run names with no number (null / NaN)


@dataclass
class Arm:
    """The runs that share every override but the pairing key, by pairing value."""

    label: str
    runs: dict[str, Run] = field(default_factory=dict)

    @property
    def is_baseline(self) -> bool:
        """All runs of the arm trained without MTA (``results.json["mta"]["enabled"]`` false)."""
        return bool(self.runs) and all(run.mta_enabled is False for run in self.runs.values())


# ------------------------------------------------------------------------------------------ reading
def _parse_overrides(items: Sequence[Any], where: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        if not isinstance(item, str) or "=" not in item:
            raise DataFormatError(f"Expected overrides of {where} to be 'key=value' strings, got {item!r}")
        key, value = item.split("=", 1)
        out[key.lstrip("+~")] = value
    return out


def _read_overrides(run_dir: Path, results: dict[str, Any]) -> dict[str, str]:
    if isinstance(results.get("overrides"), list):
        return _parse_overrides(results["overrides"], run_dir / "results.json")
    hydra_file = run_dir / ".hydra" / "overrides.yaml"
    if hydra_file.is_file():
        from omegaconf import OmegaConf

        return _parse_overrides(list(OmegaConf.load(hydra_file)), hydra_file)
    raise DataFormatError(f"Expected {run_dir / 'results.json'} to record `overrides` (or {hydra_file}), got neither")


def _read_json(path: Path, writer: str) -> dict[str, Any]:
    try:
        results = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise DataFormatError(f"Expected {path} to be a JSON file written by {writer}, got {err}") from None
    if not isinstance(results, dict):
        raise DataFormatError(f"Expected {path} to hold a JSON object, got {type(results).__name__}")
    return results


def _numbers(raw: Any) -> dict[str, float]:
    raw = raw if isinstance(raw, dict) else {}
    return {k: float(v) for k, v in raw.items()
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)}


def _without_value(raw: Any) -> set[str]:
    """The metrics ``raw`` names with no finite number (``null`` / NaN: e.g. a probe with an empty fold)."""
    raw = raw if isinstance(raw, dict) else {}
    return {k for k, v in raw.items() if v is None or (isinstance(v, float) and not math.isfinite(v))}


def _read_run(run_dir: Path, metrics_from: Path | None = None) -> Run:
    results = _read_json(run_dir / "results.json", "mta-train")
    metrics = _numbers(results.get("metrics"))
    without = _without_value(results.get("metrics"))
    if metrics_from is not None:  # a later evaluation of the run's checkpoint (mta-eval): its metrics win
        later = _read_json(run_dir / metrics_from, "mta-eval").get("metrics")
        metrics.update(_numbers(later))
        without |= _without_value(later)
    mta = results.get("mta")
    enabled = mta.get("enabled") if isinstance(mta, dict) else None
    threads = results.get("torch_threads")
    return Run(run_dir, _read_overrides(run_dir, results), metrics, enabled if isinstance(enabled, bool) else None,
               threads if isinstance(threads, int) and not isinstance(threads, bool) else None,
               frozenset(without - set(metrics)))


def _is_run_dir(path: Path) -> bool:
    return (path.is_dir() and not is_set_aside(path)
            and ((path / "results.json").is_file() or (path / ".hydra").is_dir()))


def set_aside_dirs(sweep: Path) -> list[Path]:
    """The run folders of ``sweep`` that a resumed sweep moved aside (``<run>.interrupted-<time>`` etc.)."""
    return sorted(p for p in sweep.iterdir() if p.is_dir() and is_set_aside(p)) if sweep.is_dir() else []


def read_sweep(sweep: Path, allow_missing: bool = False,
               metrics_from: Path | None = None) -> tuple[list[Run], list[Path]]:
    """Every run directory directly under ``sweep``; returns ``(runs, run dirs without results.json)``.

    ``metrics_from`` (a path relative to each run folder, e.g. ``eval/results.json`` of an ``mta-eval`` of the
    run's checkpoint) adds that file's metrics over the run's own: a sweep re-scored with a new metric without
    retraining. The arms, pairs and thread counts still come from the run's ``results.json``.

    Raises:
        DataFormatError: no run directory at all, or runs without ``results.json`` (or ``metrics_from``)
            (unless ``allow_missing``).
    """
    if metrics_from is not None and Path(metrics_from).is_absolute():
        raise DataFormatError(f"Expected `--metrics-from` to be relative to each run folder, got {str(metrics_from)!r}")
    if not sweep.is_dir():
        raise DataFormatError(f"Expected `sweep_dir` to be a directory, got {str(sweep)!r}")
    dirs = sorted((p for p in sweep.iterdir() if _is_run_dir(p)), key=lambda p: (len(p.name), p.name))
    if not dirs:
        raise DataFormatError(
            f"Expected {sweep} to hold run directories (<n>/results.json of a Hydra multirun), found none. "
            "HINT: pass the sweep directory (hydra.sweep.dir), e.g. multirun/compare/<date>"
        )
    needed = ["results.json"] + ([str(metrics_from)] if metrics_from is not None else [])
    missing = [p for p in dirs if not all((p / name).is_file() for name in needed)]
    if missing and not allow_missing:
        names = ", ".join(p.name for p in missing)
        what = "a results.json" if metrics_from is None else " and ".join(needed)
        raise DataFormatError(
            f"Expected every run of {sweep} to have {what}, got {len(missing)} of {len(dirs)} without "
            f"{'one' if metrics_from is None else 'them'}: {names}. HINT: the run (or its evaluation) failed or is "
            "still running; rerun it, or pass --allow-missing to leave it out"
        )
    return [_read_run(p, metrics_from) for p in dirs if p not in missing], missing


# ------------------------------------------------------------------------------------------ grouping
def group_arms(runs: Sequence[Run], pair_key: str = PAIR_KEY) -> list[Arm]:
    """Arms keyed by the overrides that vary between runs (the pairing key left out), in first-seen order.

    Raises:
        MTAError: a run lacks the pairing key, or one arm has two runs of the same pairing value.
    """
    keys = sorted({k for run in runs for k in run.overrides if k != pair_key})
    varying = [k for k in keys if len({run.overrides.get(k) for run in runs}) > 1]
    arms: dict[str, Arm] = {}
    for run in runs:
        if pair_key not in run.overrides:
            raise MTAError(
                f"Expected every run to set `{pair_key}` (the pairing key), got none in {run.path}. "
                f"HINT: sweep it (`{pair_key}=0,1,2`) or pass --pair-key"
            )
        label = ",".join(f"{k}={run.overrides.get(k, '<unset>')}" for k in varying) or "all runs"
        arm = arms.setdefault(label, Arm(label))
        value = run.overrides[pair_key]
        if value in arm.runs:
            raise MTAError(
                f"Expected one run per `{pair_key}` in arm `{label}`, got two with {pair_key}={value}: "
                f"{arm.runs[value].path} and {run.path}"
            )
        arm.runs[value] = run
    return list(arms.values())


def pick_baseline(arms: Sequence[Arm], label: str | None = None) -> Arm:
    """The arm given by ``label``, else the only arm trained without MTA.

    Raises:
        MTAError: ``label`` is not an arm, or no / several arms ran without MTA.
    """
    labels = [arm.label for arm in arms]
    if label is not None:
        for arm in arms:
            if arm.label == label:
                return arm
        raise MTAError(f"Expected `--baseline` to be one of {labels}, got {label!r}")
    candidates = [arm for arm in arms if arm.is_baseline]
    if len(candidates) != 1:
        raise MTAError(
            f"Expected exactly one arm trained without MTA to serve as baseline, got {len(candidates)} among "
            f"{labels}. HINT: pass --baseline <arm label>"
        )
    return candidates[0]


# ------------------------------------------------------------------------------------------ statistics
def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1; NaN for fewer than two values)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    return float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else math.nan


def bootstrap_ci(
    diffs: Sequence[float], resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``diffs`` (resampled with replacement).

    One difference has no spread to resample: its interval is NaN (not the point itself, which would read as
    an interval that excludes 0).

    Example:
        >>> bootstrap_ci([1.0, 1.0, 1.0])
        (1.0, 1.0)
        >>> bootstrap_ci([0.3])
        (nan, nan)
    """
    d = np.asarray(diffs, dtype=np.float64)
    if d.size < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(resamples, d.size))].mean(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return float(low), float(high)


def paired_diffs(arm: Arm, baseline: Arm, metric: str, allow_unpaired: bool = False) -> list[float]:
    """``arm − baseline`` of ``metric`` for every pairing value both have, in sorted order.

    Raises:
        MTAError: pairing values present in one arm only (unless ``allow_unpaired``).
    """
    only = sorted(set(arm.runs) ^ set(baseline.runs))
    if only and not allow_unpaired:
        raise MTAError(
            f"Expected arms `{arm.label}` and `{baseline.label}` to have the same seeds, got unpaired seeds {only}. "
            "HINT: rerun the missing runs, or pass --allow-unpaired to compare the common seeds only"
        )
    common = sorted(set(arm.runs) & set(baseline.runs), key=_seed_order)
    return [arm.runs[s].metrics[metric] - baseline.runs[s].metrics[metric] for s in common
            if metric in arm.runs[s].metrics and metric in baseline.runs[s].metrics]


def _seed_order(value: str) -> tuple[int, float | str]:
    try:
        return 0, float(value)
    except ValueError:
        return 1, value


def summarise(arms: Sequence[Arm], baseline: Arm, metrics: Sequence[str], resamples: int = RESAMPLES,
              seed: int = BOOTSTRAP_SEED, allow_unpaired: bool = False) -> list[dict[str, Any]]:
    """One row per (arm, metric) with ``n, mean, std`` and, for non-baseline arms, the paired difference."""
    rows: list[dict[str, Any]] = []
    for arm in arms:
        for metric in metrics:
            values = [run.metrics[metric] for _, run in sorted(arm.runs.items(), key=lambda kv: _seed_order(kv[0]))
                      if metric in run.metrics]
            mean, std = mean_std(values)
            row: dict[str, Any] = {"arm": arm.label, "baseline": arm is baseline, "metric": metric,
                                   "n": len(values), "mean": mean, "std": std,
                                   "min": min(values) if values else math.nan,
                                   "max": max(values) if values else math.nan}
            if arm is not baseline:
                diffs = paired_diffs(arm, baseline, metric, allow_unpaired)
                low, high = bootstrap_ci(diffs, resamples, seed)
                noise = noise_floor(baseline, metric)
                diff = mean_std(diffs)[0]
                row.update(n_pairs=len(diffs), diff_mean=diff, ci_low=low, ci_high=high,
                           effect_over_noise=diff / noise if noise and not math.isnan(noise) else math.nan,
                           **paired_stats(diffs))
            rows.append(row)
    return rows


def noise_floor(baseline: Arm, metric: str) -> float:
    """The baseline's own spread over seeds for ``metric``: its sample standard deviation (NaN below 2 runs).

    An effect smaller than this is what reseeding the baseline alone moves the metric by.
    """
    return mean_std([run.metrics[metric] for run in baseline.runs.values() if metric in run.metrics])[1]


def thread_counts(runs: Sequence[Run]) -> dict[int | None, int]:
    """How many runs ran at each ``torch_threads`` (None: not recorded, runs of an older mta-train)."""
    counts: dict[int | None, int] = {}
    for run in runs:
        counts[run.torch_threads] = counts.get(run.torch_threads, 0) + 1
    return counts


# ------------------------------------------------------------------------------------------ writing
CSV_FIELDS = ("arm", "baseline", "metric", "n", "mean", "std", "min", "max", "n_pairs", "diff_mean", "ci_low",
              "ci_high", "effect_over_noise", "sd_diff", "t_low", "t_high", "p_signflip", "p_exact", "p_floor", "d_z",
              "n_positive", "n_negative", "mde_dz", "mde_diff")
LOWER_IS_BETTER = frozenset({"GT-NLL", "GT-PPL", "mATE", "mASE", "mAOE", "mAVE", "mAAE"})


def lower_is_better(metric: str) -> bool:
    """Metrics where a lower value is better: :data:`LOWER_IS_BETTER`, and any key whose last ``/`` part is or
    ends with ``nll``, ``ppl``, ``loss`` or ``error`` (``colour/nll``, ``val/lm_loss``)."""
    last = metric.rsplit("/", 1)[-1].lower()
    return metric in LOWER_IS_BETTER or any(last == s or last.endswith(("_" + s, "-" + s))
                                            for s in ("nll", "ppl", "loss", "error"))


def _label(metric: str) -> str:
    return f"{metric} ↓" if lower_is_better(metric) else metric


def _fmt(value: Any, digits: int = 4) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.{digits}f}"
    return str(value)


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """``summary.csv``: the rows of :func:`summarise`, full precision (``repr`` of the floats)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_FIELDS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    with atomic_open(path) as handle:
        handle.write(buffer.getvalue())
    return path


def _star(row: dict[str, Any]) -> str:
    low, high = row["ci_low"], row["ci_high"]
    return "*" if not (math.isnan(low) or math.isnan(high)) and (low > 0 or high < 0) else ""


def _p(value: float) -> str:
    return "nan" if math.isnan(value) else f"{value:.4g}"


def _signs(row: dict[str, Any]) -> str:
    text = f"{row['n_positive']}/{row['n_pairs']} > 0"
    return text + (f", {row['n_negative']} < 0" if row["n_negative"] else "")


def paired_tests_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    """``## Paired tests``: one line per (arm, metric) with the t-interval, exact p, d_z, signs and the MDE."""
    lines = ["", "## Paired tests arm − baseline (by seed)", "",
             "diff: mean paired difference in the metric's units (↓: lower is better, a negative diff is a gain). "
             "t-interval: 95 % Student-t. p: exact two-sided sign-flip p (floor 2/2^n). d_z: diff / sd of the "
             "differences. σ_base: diff / the baseline's std over seeds. signs: pairs > 0 of all pairs (and those "
             "< 0). MDE: the effect a paired t-test with these n detects with 80 % power at α = 0.05 (d_z; metric "
             "units with the observed sd of the differences).", "",
             "| arm | metric | n | diff | 95 % t-interval | p (sign-flip) | d_z | σ_base | signs | MDE d_z (units) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["baseline"]:
            continue
        exact = "" if r.get("p_exact", True) else " (MC)"
        lines.append(
            f"| {r['arm']} | {_label(r['metric'])} | {r['n_pairs']} | {_fmt(r['diff_mean'])} | "
            f"[{_fmt(r['t_low'])}, {_fmt(r['t_high'])}] | {_p(r['p_signflip'])}{exact} (≥ {_p(r['p_floor'])}) | "
            f"{_fmt(r['d_z'], 2)} | {_fmt(r['effect_over_noise'], 2)} | {_signs(r)} | "
            f"{_fmt(r['mde_dz'], 2)} ({_fmt(r['mde_diff'])}) |")
    return lines


def markdown(rows: Sequence[dict[str, Any]], notes: Sequence[str], extra: Sequence[str] = ()) -> str:
    """The per-arm table (mean ± std), the noise floor, the paired-difference table (mean, 95 % bootstrap
    interval), the paired tests (:func:`paired_tests_table`), then ``extra`` lines (the success criteria)."""
    metrics = list(dict.fromkeys(row["metric"] for row in rows))
    arms = list(dict.fromkeys(row["arm"] for row in rows))
    cell = {(row["arm"], row["metric"]): row for row in rows}
    header = "| arm | " + " | ".join(_label(m) for m in metrics) + " |"
    lines = ["# mta-compare summary", "", "## Per arm: mean ± std over seeds (n runs)", "",
             header, "|---|" + "---|" * len(metrics)]
    for arm in arms:
        tag = " (baseline)" if cell[(arm, metrics[0])]["baseline"] else ""
        values = [cell[(arm, m)] for m in metrics]
        lines.append(f"| {arm}{tag} | " + " | ".join(
            f"{_fmt(r['mean'])} ± {_fmt(r['std'])} (n={r['n']})" for r in values) + " |")
    base = next(arm for arm in arms if cell[(arm, metrics[0])]["baseline"])
    lines += ["", "## Noise floor: the baseline over seeds", "",
              "| | " + " | ".join(_label(m) for m in metrics) + " |", "|---|" + "---|" * len(metrics),
              "| std (ddof = 1) | " + " | ".join(_fmt(cell[(base, m)]["std"]) for m in metrics) + " |",
              "| range (max − min) | " + " | ".join(
                  _fmt(cell[(base, m)]["max"] - cell[(base, m)]["min"]) for m in metrics) + " |"]
    lines += ["", "## Paired difference arm − baseline (by seed): mean [95 % bootstrap interval] (pairs)", "",
              "`*`: the interval excludes 0. `/σ`: the mean difference in units of the baseline's std over seeds.",
              "", header, "|---|" + "---|" * len(metrics)]
    for arm in arms:
        values = [cell[(arm, m)] for m in metrics]
        if values[0]["baseline"]:
            continue
        lines.append(f"| {arm} | " + " | ".join(
            f"{_fmt(r['diff_mean'], 4)} [{_fmt(r['ci_low'])}, {_fmt(r['ci_high'])}]{_star(r)} ({r['n_pairs']}; "
            f"{_fmt(r['effect_over_noise'], 2)} σ)" for r in values) + " |")
    lines += paired_tests_table(rows)
    lines += list(extra)
    return "\n".join(lines + [""] + [f"- {note}" for note in notes]) + "\n"


def plot(arms: Sequence[Arm], rows: Sequence[dict[str, Any]], metrics: Sequence[str], path: Path) -> Path:
    """``summary.png``: per metric, the arms (bar = mean ± std, dots = seeds) above the paired differences
    (mean with its bootstrap interval, dots = the pairs, zero line) of every arm against the baseline (``arms[0]``),
    each arm in one colour in both rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(metrics), figsize=(2.6 * len(metrics), 5.6), squeeze=False)
    cell = {(row["arm"], row["metric"]): row for row in rows}
    others = [arm for arm in arms if "diff_mean" in cell[(arm.label, metrics[0])]]
    for top, bottom, metric in zip(axes[0], axes[1], metrics):
        for i, arm in enumerate(arms):
            values = [run.metrics[metric] for run in arm.runs.values() if metric in run.metrics]
            mean, std = mean_std(values)
            top.bar(i, mean, yerr=0.0 if math.isnan(std) else std, capsize=4, alpha=0.6, color=f"C{i % 10}")
            top.scatter([i] * len(values), values, s=12, color="black", zorder=3)
        top.set_xticks(range(len(arms)), [arm.label for arm in arms], rotation=30, ha="right", fontsize=7)
        top.set_title(metric, fontsize=9)
        for i, arm in enumerate(others):
            row = cell[(arm.label, metric)]
            low, high = row["ci_low"] - row["diff_mean"], row["ci_high"] - row["diff_mean"]
            colour = f"C{arms.index(arm) % 10}"
            bottom.errorbar(i, row["diff_mean"], yerr=[[-low], [high]], fmt="o", capsize=4, color=colour)
            pairs = paired_diffs(arm, arms[0], metric, allow_unpaired=True)
            bottom.scatter([i + 0.18] * len(pairs), pairs, s=9, color="black", zorder=3)
        bottom.axhline(0.0, color="grey", linewidth=0.8)
        bottom.set_xticks(range(len(others)), [f"{arm.label} − base" for arm in others], rotation=30, ha="right",
                          fontsize=7)
        bottom.set_title(f"{metric}\npaired diff, 95 % CI", fontsize=8)
    fig.tight_layout()
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=110)
    plt.close(fig)
    return path


def compare(sweep: Path, out: Path | None = None, metrics: Sequence[str] = METRICS, pair_key: str = PAIR_KEY,
            baseline: str | None = None, resamples: int = RESAMPLES, bootstrap_seed: int = BOOTSTRAP_SEED,
            allow_missing: bool = False, allow_unpaired: bool = False,
            metrics_from: Path | None = None, criteria: Path | None = None) -> dict[str, Any]:
    """Read ``sweep``, write ``summary.{md,csv,png}`` into ``out`` (default: ``sweep``); return rows and paths.

    ``criteria``: a YAML file of success rules (:mod:`mta_plugin.cli._criteria`); its metrics are added to
    ``metrics``, and the result's ``"criteria"`` holds one verdict per rule (also in ``summary.md``).
    """
    if resamples < 1:
        raise MTAError(f"Expected `--resamples` to be a positive int, got {resamples}")
    if criteria is not None:
        metrics = list(dict.fromkeys([*metrics, *_criteria_metrics(criteria)]))
    runs, missing = read_sweep(sweep, allow_missing, metrics_from)
    if not runs:
        raise DataFormatError(f"Expected at least one run of {sweep} with a results.json, got none")
    arms = group_arms(runs, pair_key)
    base = pick_baseline(arms, baseline)
    arms = [base] + [arm for arm in arms if arm is not base]  # the baseline first in every table and plot
    reported = [m for m in metrics if any(m in run.metrics for run in runs)]
    if not reported:
        raise DataFormatError(f"Expected the runs of {sweep} to report some of {list(metrics)}, got none")
    rows = summarise(arms, base, reported, resamples, bootstrap_seed, allow_unpaired)
    extra: list[str] = []
    verdicts: list[dict[str, Any]] | None = None
    if criteria is not None:
        from mta_plugin.cli import _criteria

        arm_overrides = {arm.label: next(iter(arm.runs.values())).overrides for arm in arms}
        named = [m for m in metrics if m in reported or any(m in run.without_value for run in runs)]
        parsed = _criteria.load_criteria(Path(criteria), arm_overrides, base.label, named,
                                         allow_absent_arms=allow_missing)
        verdicts = _criteria.evaluate(parsed, rows)
        extra = _criteria.markdown(parsed, verdicts)
    notes = [f"{len(runs)} runs in {len(arms)} arms, paired by `{pair_key}`; baseline: `{base.label}`.",
             f"Interval: percentile bootstrap of the mean paired difference, {resamples} resamples, "
             f"numpy default_rng({bootstrap_seed}).",
             "std: sample standard deviation (ddof = 1).",
             f"Sign-flip p: exact (all 2^n sign patterns) up to n = {MAX_EXACT_PAIRS} pairs, else a Monte Carlo of "
             f"{MONTE_CARLO_PATTERNS} patterns, numpy default_rng({MONTE_CARLO_SEED}), marked (MC). MDE: noncentral t "
             "(exact), two-sided α = 0.05, power 0.80."]
    if any(not row.get("p_exact", True) for row in rows):
        notes.append("Some p-values are Monte Carlo estimates (more than 20 pairs): marked (MC).")
    aside = set_aside_dirs(sweep)
    if aside:
        notes.append(f"{len(aside)} run folder(s) moved aside by a resumed sweep ignored: "
                     f"{', '.join(p.name for p in aside)}.")
    threads = thread_counts(runs)
    if len(threads) > 1:
        spread = ", ".join(f"{n} at {'unrecorded' if t is None else t}" for t, n in threads.items())
        notes.append(f"WARNING: the runs ran at different torch thread counts ({spread}): the thread count alone "
                     "changes how reductions round and moves the metrics; rerun at one `torch_threads`.")
        warnings.warn(f"mta-compare: runs at different torch thread counts ({spread})", MTAWarning, stacklevel=2)
    elif None not in threads:
        notes.append(f"Every run at torch_threads = {next(iter(threads))}.")
    if metrics_from is not None:
        notes.append(f"Metrics of each run's `{metrics_from}` over its results.json (a re-evaluation).")
    if missing:
        notes.append(f"{len(missing)} run(s) without results.json left out: {', '.join(p.name for p in missing)}.")
    absent = [m for m in metrics if m not in reported]
    if absent:
        notes.append(f"Not reported by any run: {', '.join(absent)}.")
    out = out or sweep
    out.mkdir(parents=True, exist_ok=True)
    with atomic_open(out / "summary.md") as handle:
        handle.write(markdown(rows, notes, extra))
    paths = {"md": out / "summary.md", "csv": write_csv(rows, out / "summary.csv"),
             "png": plot(arms, rows, reported, out / "summary.png")}
    return {"rows": rows, "paths": paths, "baseline": base.label, "missing": [str(p) for p in missing],
            "ignored": [str(p) for p in aside], "criteria": verdicts}


def _criteria_metrics(path: Path) -> list[str]:
    """The metrics a criteria file's rules name (its full check comes once the sweep is read)."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError):
        return []  # load_criteria reports it with the file's name
    rules = data.get("rules") if isinstance(data, dict) else None
    return [str(r["metric"]) for r in rules or [] if isinstance(r, dict) and "metric" in r]


def noise_floor_line(rows: Sequence[dict[str, Any]]) -> str:
    """One line: the baseline's std over seeds per metric (what reseeding alone moves it by)."""
    parts = [f"{row['metric']} ±{_fmt(row['std'])}" for row in rows if row["baseline"]]
    return "noise floor (baseline std over seeds): " + ", ".join(parts)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="mta-compare", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep_dir", type=Path, help="a Hydra multirun directory (<sweep>/<n>/results.json)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: the sweep directory)")
    parser.add_argument("--metrics", nargs="+", default=list(METRICS), help="metric keys of results.json")
    parser.add_argument("--pair-key", default=PAIR_KEY, help="override that pairs runs across arms (default: seed)")
    parser.add_argument("--baseline", default=None, help="arm label of the baseline (default: the arm without MTA)")
    parser.add_argument("--resamples", type=int, default=RESAMPLES, help="bootstrap resamples (default: 10000)")
    parser.add_argument("--bootstrap-seed", type=int, default=BOOTSTRAP_SEED, help="bootstrap generator seed")
    parser.add_argument("--allow-missing", action="store_true", help="leave out runs without results.json")
    parser.add_argument("--allow-unpaired", action="store_true", help="compare the seeds common to both arms")
    parser.add_argument("--metrics-from", type=Path, default=None,
                        help="a results.json relative to each run folder whose metrics are used over the run's own "
                             "(e.g. eval/results.json of `mta-eval checkpoint=<run>/checkpoints/last.ckpt "
                             "hydra.run.dir=<run>/eval`)")
    parser.add_argument("--criteria", type=Path, default=None,
                        help="a YAML file of success rules written before the results (PASS / FAIL per rule; "
                             "schema in docs/evaluating_mta.md); its metrics are added to --metrics")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of ``mta-compare``."""
    args = parse_args(argv)
    result = compare(args.sweep_dir, args.out, args.metrics, args.pair_key, args.baseline, args.resamples,
                     args.bootstrap_seed, args.allow_missing, args.allow_unpaired, args.metrics_from, args.criteria)
    print(result["paths"]["md"].read_text(encoding="utf-8"))
    print(noise_floor_line(result["rows"]))
    if result["criteria"] is not None:
        verdicts = result["criteria"]
        print(f"criteria: {sum(v['passed'] for v in verdicts)}/{len(verdicts)} PASS (" + ", ".join(
            f"{v['rule']} {v['result']}" for v in verdicts) + ")")
    print("\n".join(f"wrote {path}" for path in result["paths"].values()))


if __name__ == "__main__":
    main()
