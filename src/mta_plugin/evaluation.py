"""Evaluate a reference-stack module on a loader: metrics, plots, BEV pictures, ``results.json``."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch


@dataclass
class EvaluationResult:
    """Metrics of one evaluation plus a few samples kept for pictures."""

    metrics: dict[str, float]
    samples: list[dict[str, Any]] = field(default_factory=list)
    plots: list[str] = field(default_factory=list)


def _cpu(value: Any) -> Any:
    return value.detach().cpu() if torch.is_tensor(value) else value


def evaluate_module(
    module: Any,
    loader: Iterable[Mapping[str, Any]],
    keep_samples: int = 4,
    progress: bool = True,
    plot_dir: str | os.PathLike | None = None,
) -> EvaluationResult:
    """Run ``module.predict_batch`` over ``loader`` and compute ``module.build_metrics()``.

    ``module`` is a :class:`~mta_plugin.reference.lit.ReferenceLitModule` or anything with
    ``predict_batch(batch)``, ``build_metrics()`` and ``device``.
    """
    from mta_plugin.reference.lit import batch_targets

    metrics = module.build_metrics()
    samples: list[dict[str, Any]] = []
    iterator: Iterable = loader
    if progress:
        try:
            from tqdm.auto import tqdm

            iterator = tqdm(loader, desc="evaluate", leave=False)
        except ImportError:  # pragma: no cover - tqdm comes with lightning
            pass
    was_training = module.training
    module.eval()
    try:
        with torch.no_grad():
            for batch in iterator:
                batch = _to_device(batch, module.device)
                preds = [{k: _cpu(v) for k, v in p.items()} for p in module.predict_batch(batch)]
                targets = [{k: _cpu(v) for k, v in t.items()} for t in batch_targets(batch)]
                for metric in metrics.values():
                    metric.update(preds, targets)
                for pred, target, token in zip(preds, targets, batch["sample_tokens"]):
                    if len(samples) < keep_samples:
                        samples.append({"pred": pred, "target": target, "sample_token": token})
    finally:
        module.train(was_training)
    values: dict[str, float] = {}
    for metric in metrics.values():
        values.update({k: float(v) for k, v in metric.compute().items()})
    plots: list[str] = []
    if plot_dir is not None and "detection" in metrics:
        plots = [str(p) for p in metrics["detection"].save_plots(plot_dir)]
    return EvaluationResult(values, samples, plots)


def _to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    def move(v: Any) -> Any:
        if torch.is_tensor(v):
            return v.to(device)
        if isinstance(v, list):
            return [move(x) for x in v]
        return v

    return {k: move(v) for k, v in batch.items()}


def draw_samples(samples: list[dict[str, Any]], directory: str | os.PathLike, extent: float = 51.2) -> list[Path]:
    """One BEV PNG per kept sample: GT (solid) and predicted (dashed) boxes, predicted captions."""
    from mta_plugin.data import draw_bev

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, s in enumerate(samples):
        pred, target = s["pred"], s["target"]
        keep = pred["scores"] >= 0.3 if len(pred["scores"]) else pred["scores"].bool()
        path = directory / f"bev_{i:02d}.png"
        draw_bev(
            target["boxes"], target["labels"], pred["boxes"][keep], pred["labels"][keep],
            pred_captions=[c for c, k in zip(pred["captions"], keep.tolist()) if k] or None,
            captions=list(target["captions"]) or None,
            path=path, extent=extent, title=f"sample {s['sample_token'][:8]}: GT solid, predicted dashed",
        )
        paths.append(path)
    return paths


def write_json_atomic(path: str | os.PathLike, payload: Mapping[str, Any]) -> Path:
    """Write JSON so that the file is either the old one or the complete new one.

    Written through :func:`mta_plugin._fileio.atomic_open` (temporary file, fsync, umask mode,
    ``os.replace``); an exception midway leaves the previous ``path`` as it was. Non-finite
    floats become ``null`` (strict JSON).
    """
    from mta_plugin._fileio import atomic_open

    path = Path(path)
    with atomic_open(path, "w") as f:
        json.dump(_jsonable(payload), f, indent=2, sort_keys=True, allow_nan=False)
        f.write("\n")
    return path


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if torch.is_tensor(value):
        return _jsonable(value.tolist())
    if isinstance(value, Path):
        return str(value)
    return value
