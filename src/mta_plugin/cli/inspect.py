"""``mta-inspect``: print every module of the configured model with its output type and shape."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from mta_plugin.cli import CONFIG_PATH, VERSION_BASE
from mta_plugin.cli._app import run_reported


def run_inspect(cfg: DictConfig) -> str:
    """Everything ``mta-inspect`` does: one training forward, then the table of module outputs."""
    from mta_plugin.cli._validate import validate_config

    validate_config(cfg, "inspect")
    from mta_plugin.cli._common import build_datamodule, build_model, output_dir
    from mta_plugin.inspect_modules import format_records, inspect_modules

    out = output_dir(cfg)
    dm = build_datamodule(cfg, "fit")
    module = build_model(cfg, dm, out)
    batch = next(iter(dm.train_dataloader()))
    module.train()
    records = inspect_modules(module, lambda: module.stack.forward_train(batch), max_depth=cfg.depth)
    if cfg.filter:
        records = [r for r in records if cfg.filter in r.path]
    table = format_records(records)
    print(table)
    print("\nTap syntax: {module: <path>, select: <selector>}, e.g. "
          "{module: stack.caption_head.visual_blocks.3, select: '[:, 0]'}; paths are relative to the "
          "LightningModule (`stack.` = the wrapped model). On the command line, quote a value with braces "
          "for Hydra: 'mta.bla.tap.module=\"stack.caption_head.visual_blocks.{layer_index}\"'.")
    return table


@hydra.main(config_path=CONFIG_PATH, config_name="inspect", version_base=VERSION_BASE)
def main(cfg: DictConfig) -> None:
    run_reported(cfg, "mta-inspect", run_inspect)


if __name__ == "__main__":
    main()
