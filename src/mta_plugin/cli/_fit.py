"""One ``mta-train`` run: train with MTA, evaluate, export, write ``results.json`` and BEV pictures.

:func:`fit_run` is the run itself, for a config that is checked and whose preparation stages are ready;
:func:`mta_plugin.cli.train.run_train` checks the config and prepares the stages first (stage 1 of
:mod:`mta_plugin.reference.stages` is itself a :func:`fit_run`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf


def fit_run(cfg: DictConfig) -> dict[str, Any]:
    """Train, evaluate and export one run of a checked config whose stages are ready (what ``mta-train`` does
    after :func:`mta_plugin.cli._validate.validate_config` and :func:`mta_plugin.reference.stages.prepare_stages`;
    stage 1 is such a run)."""
    import lightning.pytorch as pl
    from hydra.utils import instantiate

    from mta_plugin._fileio import atomic_open
    from mta_plugin.cli._common import (
        build_callbacks,
        build_datamodule,
        build_model,
        find_callback,
        finish_loggers,
        output_dir,
    )
    from mta_plugin.lightning import MTACallback

    start = time.perf_counter()
    out = output_dir(cfg)
    resume = _resume_checkpoint(cfg.get("ckpt_path"))
    with atomic_open(out / "config.yaml") as handle:
        handle.write(OmegaConf.to_yaml(cfg, resolve=True))
    threads = _set_threads(cfg.get("torch_threads"))
    pl.seed_everything(cfg.seed, workers=True)
    dm = build_datamodule(cfg, "fit")
    model = build_model(cfg, dm, out)
    set_gt_box_evaluation(model, cfg.evaluate)
    if resume is not None:
        _check_resume_fits(model, resume, cfg)
    callbacks = build_callbacks(cfg)
    logger = instantiate(cfg.logger) if cfg.get("logger") else False
    trainer: pl.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=logger)
    trainer.fit(model, datamodule=dm, ckpt_path=str(resume[0]) if resume is not None else None)
    mta_callback = find_callback(callbacks, MTACallback)
    results: dict[str, Any] = {
        "global_step": trainer.global_step,
        "torch_threads": threads,
        "resumed_from": str(resume[0]) if resume is not None else None,
        "mta": {"enabled": bool(cfg.mta.get("enabled", True)),
                "stats": mta_callback.state_dict()["stats"] if mta_callback is not None else None},
        "train": {"wall_time_s": round(time.perf_counter() - start, 2), "global_step": trainer.global_step,
                  "final_losses": {k: float(v) for k, v in trainer.callback_metrics.items()
                                   if k.startswith("train/") and k.endswith("_epoch")}},
        "output_dir": str(out),
        "overrides": _overrides(),
        "init_from": getattr(model, "init_from_report", None),  # model.init_from: loaded / missing / unexpected
        "stages": OmegaConf.to_container(cfg.stages.used) if cfg.get("stages") else None,
    }
    if trainer.is_global_zero:
        _after_fit(cfg, model, dm, trainer, logger, out, results)
        finish_loggers(trainer.loggers)
    results["wall_time_s"] = round(time.perf_counter() - start, 2)
    from mta_plugin._fileio import atomic_write_json
    from mta_plugin.cli._app import RUN_JSON

    atomic_write_json(out / "results.json", results, **RUN_JSON)
    _print_summary(results, out)
    return results


def _set_threads(threads: int | None) -> int:
    """Apply ``torch_threads`` (a positive int, checked by validate_config, or None for torch's default); return the
    count in force."""
    import torch

    if threads is not None:
        torch.set_num_threads(int(threads))
    return torch.get_num_threads()


def _after_fit(cfg: DictConfig, model: Any, dm: Any, trainer: Any, logger: Any, out: Path,
               results: dict[str, Any]) -> None:
    """Evaluate (results, logger, pictures) and export, on global rank 0."""
    from mta_plugin.cli._common import export_artifacts
    from mta_plugin.reference.evaluation import draw_samples, evaluate_module, log_evaluation

    if cfg.evaluate.after_fit:
        loader = dm.val_dataloader() if cfg.evaluate.split == "val" else dm.test_dataloader()
        evaluation = evaluate_module(model, loader, keep_samples=cfg.evaluate.bev_samples, plot_dir=out / "plots")
        results["metrics"] = evaluation.metrics
        checks = getattr(model, "mta_manipulation_checks", None)
        if callable(checks) and cfg.mta.get("enabled", True):  # val BLA cosine, DCA top-1 against chance, ...
            results["metrics"].update(checks(loader))
        log_evaluation(trainer.loggers, evaluation.metrics, step=trainer.global_step, prefix=cfg.evaluate.split,
                       hparams=_hparams_for_logger(cfg))
        pictures = draw_samples(evaluation.samples, out / "bev", extent=float(dm.point_cloud_range[3]))
        results["pictures"] = [str(p) for p in pictures] + evaluation.plots
        _log_images(logger, pictures)
    if cfg.export.enabled:
        batch = next(iter(dm.val_dataloader()))
        results["export"] = export_artifacts(model, batch, out / "export", onnx=cfg.export.onnx,
                                             program=cfg.export.torch_export, run_dir=out)


def set_gt_box_evaluation(model: Any, evaluate: DictConfig) -> None:
    """Apply ``evaluate.gt_box_captions`` / ``gt_box_max_objects`` to the module's metrics (fit's validation too)."""
    metrics_cfg = getattr(model, "metrics_cfg", None)
    if isinstance(metrics_cfg, dict):
        metrics_cfg["gt_box_captions"] = bool(evaluate.get("gt_box_captions", True))
        metrics_cfg["gt_box_max_objects"] = evaluate.get("gt_box_max_objects")


def _resume_checkpoint(ckpt_path: Any) -> tuple[Path, dict[str, Any]] | None:
    """The checkpoint to resume from, read once up front so that a bad file stops the run before any work."""
    if not ckpt_path:
        return None
    from mta_plugin.cli._load import load_checkpoint_file

    path = Path(str(ckpt_path))
    payload = load_checkpoint_file(path)
    from mta_plugin.errors import DataFormatError

    if "optimizer_states" not in payload or "global_step" not in payload:
        raise DataFormatError(
            f"Expected `ckpt_path={path}` to be a full Lightning checkpoint (optimizer state, global step), got "
            "one without them. HINT: resume from `checkpoints/last.ckpt`; `inference.ckpt` holds weights only."
        )
    return path, payload


def _check_resume_fits(model: Any, resume: tuple[Path, dict[str, Any]], cfg: DictConfig) -> None:
    """Refuse, in one summarised message, a checkpoint whose weights do not fit the configured model."""
    from mta_plugin.cli._load import shapes, summarize_mismatch
    from mta_plugin.errors import DataFormatError

    prefix = f"{cfg.mta.get('attribute', 'mta')}."
    problem = summarize_mismatch(shapes(model.state_dict(), prefix), shapes(resume[1]["state_dict"], prefix))
    if problem:
        raise DataFormatError(
            f"Expected `ckpt_path={resume[0]}` to fit the configured model, got: {problem}. HINT: resume with the "
            "config of the run that wrote it (its `config.yaml`, e.g. the same `experiment=` and `model=`)."
        )


def _hparams_for_logger(cfg: DictConfig) -> dict[str, Any]:
    """The run's config (no paths) for the logger's hparams table, next to the final metrics."""
    from mta_plugin.cli._common import run_config

    plain = run_config(cfg)
    return {k: plain[k] for k in ("seed", "mta", "model", "optimizer", "loss_weights", "data", "trainer")
            if k in plain}


def _overrides() -> list[str]:
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


def _log_images(logger: Any, paths: list[Path]) -> None:
    experiment = getattr(logger, "experiment", None)
    if experiment is None or not hasattr(experiment, "add_image"):
        return
    import numpy as np
    from PIL import Image

    for i, path in enumerate(paths):
        experiment.add_image(f"bev/{i}", np.asarray(Image.open(path).convert("RGB")), dataformats="HWC")
    experiment.flush()


def _print_summary(results: dict[str, Any], out: Path) -> None:
    from mta_plugin.cli._common import log

    metrics = results.get("metrics", {})
    keys = ["mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "CIDEr@0.5", "BLEU-4@0.5", "METEOR@0.5",
            "ROUGE-L@0.5", "CIDEr@0.25", "BLEU-4@0.25", "GT-CIDEr", "GT-BLEU-4", "GT-ROUGE-L", "GT-NLL"]
    lines = [f"{k:>12}: {metrics[k]:.4f}" for k in keys if isinstance(metrics.get(k), float)]
    export = results.get("export", {})
    if export:
        lines.append(f"{'export':>12}: graph_identical={export.get('graph_identical')} "
                     f"max_abs_diff={export.get('max_abs_diff')}")
    lines.append(f"{'global step':>12}: {results['global_step']}")
    lines.append(f"{'wall time':>12}: {results['wall_time_s']:.1f} s")
    lines.append(f"{'results':>12}: {out / 'results.json'}")
    log.info("Final results\n%s", "\n".join(lines))
