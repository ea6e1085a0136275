"""``mta-export``: ONNX and ``torch.export`` of the bare inference model, with a parity check.

The example input is a batch of the data the checkpoint was trained on (its stored config); a ``data.*``
override that differs warns.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import hydra
from omegaconf import DictConfig

from mta_plugin.cli import CONFIG_PATH, VERSION_BASE
from mta_plugin.cli._app import run_reported


def run_export(cfg: DictConfig, overrides: Sequence[str] | None = None) -> dict[str, Any]:
    """Everything ``mta-export`` does; ``overrides`` are the command-line ones (None: read from Hydra)."""
    from mta_plugin.cli._validate import validate_config

    validate_config(cfg, "export")
    from mta_plugin._fileio import atomic_write_json
    from mta_plugin.cli._app import RUN_JSON
    from mta_plugin.cli._common import build_datamodule, export_artifacts, log, output_dir
    from mta_plugin.cli._load import load_checkpoint_file, load_reference_module
    from mta_plugin.cli._stored import data_config
    from mta_plugin.errors import MTAError

    out = output_dir(cfg)
    payload = load_checkpoint_file(cfg.checkpoint, cfg.allow_pickle)
    module = load_reference_module(cfg.checkpoint, payload=payload)
    dm = build_datamodule(data_config(cfg, cfg.checkpoint, payload, overrides), "validate")
    batch = next(iter(dm.val_dataloader()))
    report = export_artifacts(module, batch, out, onnx=cfg.onnx, program=cfg.torch_export)
    atomic_write_json(out / "export.json", {"checkpoint": str(cfg.checkpoint), "export": report}, **RUN_JSON)
    log.info("Export written to %s: %s", out, report)
    if cfg.torch_export and not report.get("ok", False):
        raise MTAError(f"Expected the exported graph to equal the bare model's, got differences: {report}")
    return report


@hydra.main(config_path=CONFIG_PATH, config_name="export", version_base=VERSION_BASE)
def main(cfg: DictConfig) -> None:
    run_reported(cfg, "mta-export", run_export)


if __name__ == "__main__":
    main()
