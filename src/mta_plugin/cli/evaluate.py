"""``mta-eval``: evaluate a checkpoint on a split; writes ``results.json``, plots and BEV pictures.

The data settings come from the checkpoint's run (:func:`~mta_plugin.cli._stored.data_config`): a checkpoint is
evaluated on the data it was trained on; a ``data.*`` override that differs from them warns.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import hydra
from omegaconf import DictConfig

from mta_plugin.cli import CONFIG_PATH, VERSION_BASE
from mta_plugin.cli._app import run_reported


def run_eval(cfg: DictConfig, overrides: Sequence[str] | None = None) -> dict[str, Any]:
    """Everything ``mta-eval`` does; ``overrides`` are the command-line ones (None: read from Hydra)."""
    from mta_plugin.cli._validate import validate_config

    validate_config(cfg, "eval")
    from mta_plugin._fileio import atomic_write_json
    from mta_plugin.cli._app import RUN_JSON
    from mta_plugin.cli._common import build_datamodule, log, output_dir
    from mta_plugin.cli._load import load_checkpoint_file, load_reference_module
    from mta_plugin.cli._stored import data_config, data_root_note
    from mta_plugin.data.submission import SUBMISSION_FILE, NuScenesSubmission
    from mta_plugin.reference.evaluation import draw_samples, evaluate_module

    out = output_dir(cfg)
    payload = load_checkpoint_file(cfg.checkpoint, cfg.allow_pickle)
    module = load_reference_module(cfg.checkpoint, payload=payload)
    module.metrics_cfg["meteor"] = bool(cfg.meteor)
    if cfg.mode:
        module.metrics_cfg["mode"] = str(cfg.mode)
    module.metrics_cfg["gt_box_captions"] = bool(cfg.gt_box_captions)
    module.metrics_cfg["gt_box_max_objects"] = cfg.gt_box_max_objects
    module.metrics_cfg["coherence"] = bool(cfg.coherence)
    data = data_config(cfg, cfg.checkpoint, payload, overrides)
    log.info("Data of %s: %s", cfg.checkpoint, data_root_note(data))
    dm = build_datamodule(data, "validate" if cfg.split == "val" else "test")
    loader = dm.val_dataloader() if cfg.split == "val" else dm.test_dataloader()
    submission = NuScenesSubmission.from_records(loader.dataset.samples)
    result = evaluate_module(module, loader, keep_samples=cfg.bev_samples, plot_dir=out / "plots",
                             on_prediction=submission.add)
    pictures = draw_samples(result.samples, out / "bev", extent=float(dm.point_cloud_range[3]))
    payload_out = {"checkpoint": str(cfg.checkpoint), "split": cfg.split, "metrics": result.metrics,
                   "data": data, "pictures": [str(p) for p in pictures] + result.plots,
                   "nuscenes_results": str(submission.write(out / SUBMISSION_FILE))}
    atomic_write_json(out / "results.json", payload_out, **RUN_JSON)
    main_keys = ("mAP", "NDS", "CIDEr@0.5", "BLEU-4@0.5", "METEOR@0.5", "ROUGE-L@0.5", "GT-CIDEr", "GT-NLL",
                 "coherence/class", "coherence/direction", "coherence/distance")
    log.info("Evaluation of %s on %s: %s", cfg.checkpoint, cfg.split,
             ", ".join(f"{k}={result.metrics[k]:.4f}" for k in main_keys if k in result.metrics))
    return payload_out


@hydra.main(config_path=CONFIG_PATH, config_name="eval", version_base=VERSION_BASE)
def main(cfg: DictConfig) -> None:
    run_reported(cfg, "mta-eval", run_eval)


if __name__ == "__main__":
    main()
