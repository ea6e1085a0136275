"""``mta-inspect``: print every module of the configured model with its output type and shape.

Works for any LightningModule ``model._target_``: the reference module runs its stack's training forward on a
batch of the configured data; another module runs ``mta_probe_forward()`` when it defines one (the method MTA's
callback also probes with), else ``training_step(batch, 0)`` on the first training batch of the configured
datamodule, moved to the module's device (``self.log`` calls are no-ops there: no Trainer is attached).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import hydra
from omegaconf import DictConfig

from mta_plugin.cli import CONFIG_PATH, VERSION_BASE
from mta_plugin.cli._app import run_reported

_REFERENCE_TAP_HINT = (
    "{module: stack.caption_head.visual_blocks.3, select: '[:, 0]'}; paths are relative to the LightningModule "
    "(`stack.` = the wrapped model). On the command line, quote a value with braces for Hydra: "
    "'mta.bla.tap.module=\"stack.caption_head.visual_blocks.{layer_index}\"'."
)


def run_inspect(cfg: DictConfig) -> str:
    """Everything ``mta-inspect`` does: one training forward, then the table of module outputs."""
    from mta_plugin.cli._validate import validate_config

    validate_config(cfg, "inspect")
    from mta_plugin.cli._common import build_datamodule, build_model, output_dir
    from mta_plugin.inspect_modules import format_records, inspect_modules

    out = output_dir(cfg)
    dm = build_datamodule(cfg, "fit")
    module = build_model(cfg, dm, out)
    module.train()
    records = inspect_modules(module, training_forward(module, dm), max_depth=cfg.depth)
    if cfg.filter:
        records = [r for r in records if cfg.filter in r.path]
    table = format_records(records)
    print(table)
    example = _REFERENCE_TAP_HINT if _is_reference(module) else _tap_hint(records)
    print(f"\nTap syntax: {{module: <path>, select: <selector>}}, e.g. {example}")
    return table


def training_forward(module: Any, dm: Any) -> Callable[[], Any]:
    """The one training-like forward ``mta-inspect`` records (see the module docstring for the order)."""
    if _is_reference(module):
        batch = next(iter(dm.train_dataloader()))
        return lambda: module.stack.forward_train(batch)
    probe = getattr(module, "mta_probe_forward", None)
    if callable(probe):
        return probe
    from lightning.pytorch.utilities import move_data_to_device

    batch = move_data_to_device(next(iter(dm.train_dataloader())), module.device)

    def step() -> Any:
        with warnings.catch_warnings():  # Lightning 2.x warns on every `self.log` without a Trainer, then skips it
            warnings.filterwarnings("ignore", message=r"You are trying to `self\.log\(\)`")
            return module.training_step(batch, 0)

    return step


def _is_reference(module: Any) -> bool:
    try:  # the reference stack needs the `reference` extra; a user's module does not
        from mta_plugin.reference.lit import ReferenceLitModule
    except ImportError:
        return False
    return isinstance(module, ReferenceLitModule)


def _tap_hint(records: list[Any]) -> str:
    called = [r.path for r in records if r.path != "<root>" and r.calls]
    path = called[len(called) // 2] if called else "<path>"
    return (f"{{module: {path}, select: ''}} (an empty selector keeps the whole output); paths are relative to "
            "the LightningModule, as `module.get_submodule(path)` reads them.")


@hydra.main(config_path=CONFIG_PATH, config_name="inspect", version_base=VERSION_BASE)
def main(cfg: DictConfig) -> None:
    run_reported(cfg, "mta-inspect", run_inspect)


if __name__ == "__main__":
    main()
