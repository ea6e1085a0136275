"""``mta-train``: train with MTA, evaluate, export, write ``results.json`` and BEV pictures."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import hydra
import lightning.pytorch as pl
from hydra.utils import instantiate
from lightning.pytorch.callbacks import ModelCheckpoint
from omegaconf import DictConfig, OmegaConf

from mta_plugin._fileio import atomic_open
from mta_plugin.cli import CONFIG_PATH, VERSION_BASE
from mta_plugin.cli._common import build_datamodule, build_model, export_artifacts, log, mta_config, output_dir
from mta_plugin.evaluation import draw_samples, evaluate_module, write_json_atomic
from mta_plugin.lightning import MTACallback


def run_train(cfg: DictConfig) -> dict[str, Any]:
    """Everything ``mta-train`` does, callable from Python with a composed config."""
    start = time.perf_counter()
    out = output_dir(cfg)
    with atomic_open(out / "config.yaml") as handle:
        handle.write(OmegaConf.to_yaml(cfg, resolve=True))
    pl.seed_everything(cfg.seed, workers=True)
    dm = build_datamodule(cfg, "fit")
    model = build_model(cfg, dm, out)
    mta_cfg = mta_config(cfg)
    callbacks: list[pl.Callback] = [
        MTACallback(mta_cfg, inference_checkpoint=out / "checkpoints" / "inference.ckpt",
                    warm_captions=_train_captions(dm) if cfg.get("warm_text_cache", True) else None),
        ModelCheckpoint(dirpath=out / "checkpoints", save_last=cfg.checkpoint.save_last,
                        every_n_epochs=cfg.checkpoint.every_n_epochs, save_top_k=-1),
    ]
    logger = instantiate(cfg.logger) if cfg.get("logger") else False
    trainer: pl.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=logger)
    trainer.fit(model, datamodule=dm)
    train_time = time.perf_counter() - start
    results: dict[str, Any] = {
        "mta": {"enabled": bool(mta_cfg.get("enabled", True)),
                "stats": callbacks[0].state_dict()["stats"]},
        "train": {"wall_time_s": round(train_time, 2), "global_step": trainer.global_step,
                  "final_losses": {k: float(v) for k, v in trainer.callback_metrics.items()
                                   if k.startswith("train/") and k.endswith("_epoch")}},
        "output_dir": str(out),
        "overrides": _overrides(),
    }
    if cfg.evaluate.after_fit and trainer.is_global_zero:
        loader = dm.val_dataloader() if cfg.evaluate.split == "val" else dm.test_dataloader()
        evaluation = evaluate_module(model, loader, keep_samples=cfg.evaluate.bev_samples, plot_dir=out / "plots")
        results["metrics"] = evaluation.metrics
        pictures = draw_samples(evaluation.samples, out / "bev", extent=float(dm.point_cloud_range[3]))
        results["pictures"] = [str(p) for p in pictures] + evaluation.plots
        _log_images(logger, pictures)
    if cfg.export.enabled and trainer.is_global_zero:
        batch = next(iter(dm.val_dataloader()))
        results["export"] = export_artifacts(model, batch, out / "export", onnx=cfg.export.onnx,
                                             program=cfg.export.torch_export)
    results["wall_time_s"] = round(time.perf_counter() - start, 2)
    write_json_atomic(out / "results.json", results)
    _print_summary(results, out)
    return results


def _train_captions(dm: Any) -> Any:
    """The training split's captions, read when MTA warms its text cache (None if the datamodule can't list them)."""
    if not callable(getattr(dm, "all_captions", None)):
        return None
    return lambda: dm.all_captions("train")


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


def _print_summary(results: dict[str, Any], out: Path) -> None:
    metrics = results.get("metrics", {})
    keys = ["mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "CIDEr@0.5", "BLEU-4@0.5", "METEOR@0.5",
            "ROUGE-L@0.5", "CIDEr@0.25", "BLEU-4@0.25"]
    lines = [f"{k:>12}: {metrics[k]:.4f}" for k in keys if isinstance(metrics.get(k), float)]
    export = results.get("export", {})
    if export:
        lines.append(f"{'export':>12}: graph_identical={export.get('graph_identical')} "
                     f"max_abs_diff={export.get('max_abs_diff')}")
    lines.append(f"{'wall time':>12}: {results['wall_time_s']:.1f} s")
    lines.append(f"{'results':>12}: {out / 'results.json'}")
    log.info("Final results\n%s", "\n".join(lines))


@hydra.main(config_path=CONFIG_PATH, config_name="train", version_base=VERSION_BASE)
def main(cfg: DictConfig) -> None:
    run_train(cfg)


if __name__ == "__main__":
    main()
