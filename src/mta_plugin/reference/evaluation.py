"""Evaluate a reference-stack module on a loader: metrics, plots, BEV pictures, ``results.json``."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Mapping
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
    on_prediction: Callable[[str, Mapping[str, Any]], None] | None = None,
) -> EvaluationResult:
    """Run ``module.predict_batch`` over ``loader`` and compute ``module.build_metrics()``.

    ``module`` is a :class:`~mta_plugin.reference.lit.ReferenceLitModule` or anything with
    ``predict_batch(batch)``, ``build_metrics()`` and ``device``. ``on_prediction(sample_token,
    pred)`` sees every sample's CPU predictions, the ones the metrics see (e.g.
    :meth:`mta_plugin.data.submission.NuScenesSubmission.add`).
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
                    if on_prediction is not None:
                        on_prediction(token, pred)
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


def draw_samples(
    samples: list[dict[str, Any]],
    directory: str | os.PathLike,
    extent: float = 51.2,
    top_k: int | None = 10,
    score_threshold: float | None = None,
    radius: float | None = None,
) -> list[Path]:
    """One BEV PNG per kept sample: GT (solid) and the top-k predictions (dashed), tagged captions.

    The legend states ``top_k`` and ``score_threshold`` (no hidden threshold); ``radius``
    crops to a disc around the ego car (see :func:`mta_plugin.data.draw_bev`).
    """
    from mta_plugin.data import draw_bev

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, s in enumerate(samples):
        pred, target = s["pred"], s["target"]
        path = directory / f"bev_{i:02d}.png"
        draw_bev(
            target["boxes"], target["labels"], pred["boxes"], pred["labels"],
            captions=list(target["captions"]) or None, pred_captions=list(pred["captions"]) or None,
            pred_scores=pred["scores"], top_k=top_k, score_threshold=score_threshold, radius=radius,
            path=path, extent=extent, title=f"sample {s['sample_token'][:8]}",
        )
        paths.append(path)
    return paths


def log_evaluation(
    loggers: Iterable[Any],
    metrics: Mapping[str, Any],
    step: int,
    prefix: str = "val",
    hparams: Mapping[str, Any] | None = None,
) -> dict[str, float]:
    """Send one evaluation to Lightning loggers: ``<prefix>/<name>`` scalars at ``step``, and hparams metrics.

    The after-fit evaluation of ``mta-train`` runs outside ``trainer.validate``, so nothing would reach the
    logger otherwise. Each logger gets ``log_metrics`` and ``log_hyperparams(hparams)``; a TensorBoard logger
    also gets the hparams session with these metrics, so its hparams table shows real numbers instead of the
    ``hp_metric`` placeholder (written directly: ``log_hyperparams(params, metrics)`` would log every metric a
    second time, at step 0). Non-finite values and non-numbers are left out (counted in the log).

    Returns:
        The scalars that were logged.
    """
    import logging

    scalars = {f"{prefix}/{k}": float(v) for k, v in metrics.items() if _finite_number(v)}
    left_out = len(metrics) - len(scalars)
    if left_out:
        logging.getLogger("mta_plugin").info("%d non-finite or non-numeric metrics not sent to the logger", left_out)
    for logger in loggers:
        logger.log_metrics(scalars, step=step)
        if hparams is not None:
            logger.log_hyperparams(dict(hparams))
            _tensorboard_hparams(logger, hparams, scalars)
        logger.save()
        experiment = getattr(logger, "experiment", None)
        if callable(getattr(experiment, "flush", None)):
            experiment.flush()
    return scalars


def _finite_number(value: Any) -> bool:
    if torch.is_tensor(value):
        return value.numel() == 1 and bool(torch.isfinite(value).all())
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(float(value))


def _tensorboard_hparams(logger: Any, hparams: Mapping[str, Any], scalars: Mapping[str, float]) -> None:
    """Write TensorBoard's hparams session (params + metric names) for a ``TensorBoardLogger``; others: no-op."""
    try:
        from lightning.fabric.utilities.logger import _convert_params, _flatten_dict
        from lightning.pytorch.loggers import TensorBoardLogger
        from torch.utils.tensorboard.summary import hparams as hparams_summary
    except ImportError:  # pragma: no cover - tensorboard not installed
        return
    if not isinstance(logger, TensorBoardLogger) or not scalars:
        return
    params = logger._sanitize_params(_flatten_dict(_convert_params(dict(hparams))))
    writer = logger.experiment._get_file_writer()
    for summary in hparams_summary(params, dict(scalars)):
        writer.add_summary(summary)
