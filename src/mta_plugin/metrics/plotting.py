"""Figures of the evaluation: PR curves, per-class AP / TP errors, metric bars; PNG writers.

Functions follow torchmetrics' plotting convention: they take an optional ``ax`` and
return ``(figure, axis)``. matplotlib is imported lazily (``pip install matplotlib``) and
matplotlib falls back to its Agg backend without a display, so this works headless.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.metrics.functional.nuscenes_detection import (
    TP_METRIC_KEYS,
    TP_METRICS,
    DetectionEvaluation,
)


def _pyplot():
    try:
        import matplotlib.pyplot as plt  # picks the Agg backend by itself when headless
    except ImportError as exc:
        raise ModuleNotFoundError("Plots need matplotlib: `pip install matplotlib`") from exc
    return plt


def _figure(ax: Any, size: tuple[float, float]) -> tuple[Any, Any]:
    plt = _pyplot()
    if ax is None:
        fig, ax = plt.subplots(figsize=size)
    else:
        fig = ax.get_figure()
    return fig, ax


def plot_metric_bars(values: Mapping[str, float], ax: Any = None, title: str | None = None) -> tuple[Any, Any]:
    """One bar per metric value.

    Args:
        values: metric name to value (NaN values are skipped).
        ax: axis to draw on; default: a new figure.
        title: axis title.

    Returns:
        ``(figure, axis)``.
    """
    items = [(k, float(v)) for k, v in values.items() if not math.isnan(float(v))]
    fig, ax = _figure(ax, (max(6.0, 0.45 * len(items)), 4.0))
    ax.bar(range(len(items)), [v for _, v in items], color="tab:blue")
    ax.set_xticks(range(len(items)), [k for k, _ in items], rotation=60, ha="right", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig, ax


def plot_pr_curves(evaluation: DetectionEvaluation, dist_th: float | None = None,
                   ax: Any = None) -> tuple[Any, Any]:
    """Precision-recall curve per class at one matching distance.

    Args:
        evaluation: the result kept by ``NuScenesDetection.evaluation``.
        dist_th: matching distance (m); default: the TP threshold (2 m).
        ax: axis to draw on; default: a new figure.

    Returns:
        ``(figure, axis)``.
    """
    cfg = evaluation.config
    th = cfg.dist_th_tp if dist_th is None else dist_th
    fig, ax = _figure(ax, (7.0, 5.0))
    for name in DETECTION_CLASSES:
        curve = evaluation.curves.get((name, th))
        if curve is None:
            continue
        ap = evaluation.metrics.get(f"AP/{name}@{th:g}", math.nan)
        ax.plot(curve.recall, curve.precision, label=f"{name} (AP {ap:.3f})")
    ax.axvline(cfg.min_recall, color="grey", linestyle="--", linewidth=0.8)
    ax.axhline(cfg.min_precision, color="grey", linestyle="--", linewidth=0.8)
    ax.set(xlim=(0, 1), ylim=(0, 1.05), xlabel="recall", ylabel="precision",
           title=f"Precision-recall at {th:g} m")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig, ax


def plot_class_metrics(metrics: Mapping[str, float], ax: Any = None) -> tuple[Any, Any]:
    """Grouped bars: AP and the five TP errors of every class.

    Args:
        metrics: a flat result of ``NuScenesDetection.compute``.
        ax: axis to draw on; default: a new figure.

    Returns:
        ``(figure, axis)``.
    """
    series = [("AP", "AP/{}")] + [(TP_METRIC_KEYS[m], TP_METRIC_KEYS[m] + "/{}") for m in TP_METRICS]
    fig, ax = _figure(ax, (11.0, 4.5))
    width = 0.8 / len(series)
    for s, (label, pattern) in enumerate(series):
        values = [float(metrics.get(pattern.format(c), math.nan)) for c in DETECTION_CLASSES]
        xs = [i + (s - (len(series) - 1) / 2) * width for i in range(len(DETECTION_CLASSES))]
        ax.bar(xs, [0.0 if math.isnan(v) else min(v, 1.5) for v in values], width, label=label)
    ax.set_xticks(range(len(DETECTION_CLASSES)), DETECTION_CLASSES, rotation=30, ha="right", fontsize=8)
    ax.set(ylabel="AP / error (errors clipped at 1.5)",
           title=f"mAP {metrics.get('mAP', math.nan):.3f}   NDS {metrics.get('NDS', math.nan):.3f}")
    ax.legend(fontsize=7, ncol=6)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig, ax


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write a figure as PNG atomically (temporary file in the same folder, then rename).

    Args:
        fig: a matplotlib figure.
        path: destination file.

    Returns:
        The written path.
    """
    from mta_plugin._fileio import atomic_open

    path = Path(path)
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=120)
    return path


def save_detection_plots(evaluation: DetectionEvaluation, directory: str | Path) -> list[Path]:
    """Write ``pr_curves.png`` and ``class_metrics.png`` for one detection evaluation.

    Args:
        evaluation: the result kept by ``NuScenesDetection.evaluation``.
        directory: output folder (created if needed).

    Returns:
        The written paths.
    """
    plt = _pyplot()
    out = []
    for name, (fig, _) in (("pr_curves.png", plot_pr_curves(evaluation)),
                           ("class_metrics.png", plot_class_metrics(evaluation.metrics))):
        out.append(save_figure(fig, Path(directory) / name))
        plt.close(fig)
    return out


def _monitor_runs(runs: Any) -> dict[str, list[dict[str, float]]]:
    """``{label: records}`` from a history, a CSV path / run folder, a monitor, or a mapping / list of those."""
    from mta_plugin.monitor import GradientMonitor, read_monitor_csv

    def records(source: Any) -> list[dict[str, float]]:
        if isinstance(source, GradientMonitor):
            return list(source.history)
        if isinstance(source, str | Path):
            return read_monitor_csv(source)
        return [dict(r) for r in source]

    if isinstance(runs, Mapping):
        return {str(k): records(v) for k, v in runs.items()}
    if isinstance(runs, str | Path | GradientMonitor):
        return {"run": records(runs)}
    runs = list(runs)
    if runs and isinstance(runs[0], Mapping):  # one history
        return {"run": records(runs)}
    return {(str(Path(r).parent.name) if isinstance(r, str | Path) else f"run {i}"): records(r)
            for i, r in enumerate(runs)}


def plot_monitor(
    history_or_csv: Any,
    path: str | Path | None = None,
    groups: list[str] | None = None,
    title: str | None = None,
) -> Any:
    """Per-group task vs BLA vs DCA gradient norms (log scale), their cosine and Adam's √v, over steps.

    One column of norms per run (one or two runs side by side, e.g. a λ = 0 run and the MTA run), then the
    cosine between the summed MTA gradient and the task gradient, then Adam's mean √v, all runs overlaid;
    one row per parameter group, the first row the pre-clip total gradient norms.

    Args:
        history_or_csv: a :class:`~mta_plugin.monitor.GradientMonitor` or its ``history``, a CSV logger
            ``metrics.csv`` (or a run folder above it), or ``{label: any of those}`` for several runs.
        path: PNG to write (optional).
        groups: the groups to draw (default: every group of the first run).
        title: figure title.

    Returns:
        The matplotlib figure.
    """
    plt = _pyplot()
    runs = _monitor_runs(history_or_csv)
    if not runs or not any(runs.values()):
        raise ValueError("Expected at least one monitored step to plot, got none")
    if groups is None:
        groups = []
        for recs in runs.values():
            for r in recs:
                groups += [k.rsplit("/", 1)[0] for k in r if k.endswith("/grad_task")]
        groups = list(dict.fromkeys(groups))
    labels = list(runs)
    ncols = len(labels) + 2
    fig, axes = plt.subplots(len(groups) + 1, ncols, figsize=(4.2 * ncols, 2.4 * (len(groups) + 1)),
                             squeeze=False, sharex=True)
    styles = {"grad_task": ("task (det + LM)", "tab:blue"), "grad_bla": ("λ1·BLA", "tab:red"),
              "grad_dca": ("λ2·DCA", "tab:green")}
    dashes = ["-", "--", ":", "-."]

    def series(recs: list[dict[str, float]], key: str, positive: bool = False) -> tuple[list[float], list[float]]:
        xs, ys = [], []
        for r in recs:
            if key in r:
                y = r[key]
                xs.append(r["step"])
                ys.append(y if not (positive and not y > 0) else math.nan)
        return xs, ys

    top = axes[0]
    for j, key in enumerate(("grad_total_preclip", "grad_stack_preclip")):
        for k, label in enumerate(labels):
            top[j].plot(*series(runs[label], key, True), dashes[k % 4], color="black", label=label)
        top[j].set_yscale("log")
        top[j].set_title(key.replace("_", " ").replace("preclip", "(before clipping)")
                         .replace("grad stack", "grad, model without heads"), fontsize=9)
        top[j].legend(fontsize=7)
    for ax in top[2:]:
        ax.axis("off")
    for i, group in enumerate(groups, start=1):
        row = axes[i]
        for j, label in enumerate(labels):
            ax = row[j]
            for stat, (name, color) in styles.items():
                xs, ys = series(runs[label], f"{group}/{stat}", True)
                if xs and any(y == y for y in ys):
                    ax.plot(xs, ys, color=color, label=name)
            ax.set_yscale("log")
            ax.set_title(f"{group} — {label}", fontsize=8)
            if i == 1 and ax.get_lines():
                ax.legend(fontsize=7)
            ax.set_ylabel("‖grad‖", fontsize=8)
        drawn = [ax for ax in row[: len(labels)] if ax.get_lines()]
        if len(drawn) > 1:  # one y range across the runs of a group, so their norms compare at a glance
            low = min(ax.get_ylim()[0] for ax in drawn)
            high = max(ax.get_ylim()[1] for ax in drawn)
            for ax in drawn:
                ax.set_ylim(low, high)
        for k, label in enumerate(labels):
            row[-2].plot(*series(runs[label], f"{group}/cos_mta_task"), dashes[k % 4], color="tab:purple",
                         label=label)
            xs, ys = series(runs[label], f"{group}/adam_sqrt_v", True)
            if xs:
                row[-1].plot(xs, ys, dashes[k % 4], color="tab:orange", label=label)
        row[-2].axhline(0.0, color="grey", lw=0.5)
        row[-2].set_ylim(-1.05, 1.05)
        row[-2].set_title(f"{group} — cos(MTA, task)", fontsize=8)
        row[-1].set_yscale("log")
        row[-1].set_title(f"{group} — Adam mean √v", fontsize=8)
        for ax in row[-2:]:
            if i == 1 and ax.get_lines():
                ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("step", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0, 1, 0.98) if title else None)
    if path is not None:
        save_figure(fig, path)
    return fig
