"""``mta-export``: ONNX and ``torch.export`` of the bare inference model, with a parity check."""

from __future__ import annotations

from typing import Any

import hydra
from omegaconf import DictConfig

from mta_plugin.cli import CONFIG_PATH, VERSION_BASE
from mta_plugin.cli._common import build_datamodule, export_artifacts, log, output_dir
from mta_plugin.cli._load import load_reference_module
from mta_plugin.errors import MTAError
from mta_plugin.evaluation import write_json_atomic


def run_export(cfg: DictConfig) -> dict[str, Any]:
    out = output_dir(cfg)
    module = load_reference_module(cfg.checkpoint, cfg.allow_pickle)
    dm = build_datamodule(cfg, "validate")
    batch = next(iter(dm.val_dataloader()))
    report = export_artifacts(module, batch, out, onnx=cfg.onnx, program=cfg.torch_export)
    write_json_atomic(out / "export.json", {"checkpoint": str(cfg.checkpoint), "export": report})
    log.info("Export written to %s: %s", out, report)
    if cfg.torch_export and not report.get("ok", False):
        raise MTAError(f"Exported graph differs from the bare model: {report}")
    return report


@hydra.main(config_path=CONFIG_PATH, config_name="export", version_base=VERSION_BASE)
def main(cfg: DictConfig) -> None:
    run_export(cfg)


if __name__ == "__main__":
    main()
