"""The data settings a checkpoint was trained with, and the user's overrides of them (each one warned about)."""

from __future__ import annotations

import copy
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from mta_plugin.cli._load import RUN_CONFIG_KEY, run_dir_of
from mta_plugin.cli._validate import dotted_get
from mta_plugin.errors import MTAWarning


def stored_run_config(checkpoint: str | os.PathLike, payload: Mapping[str, Any]) -> dict[str, Any] | None:
    """The run config stored in a Lightning checkpoint, else the ``config.yaml`` of its run folder, else None."""
    stored = payload.get(RUN_CONFIG_KEY)
    if isinstance(stored, Mapping):
        return dict(stored)
    config_file = run_dir_of(checkpoint) / "config.yaml"
    if config_file.is_file():
        plain = OmegaConf.to_container(OmegaConf.load(config_file), resolve=False)
        if isinstance(plain, dict):
            plain.pop("paths", None)
            return plain
    return None


def data_config(cfg: DictConfig, checkpoint: str | os.PathLike, payload: Mapping[str, Any],
                overrides: Sequence[str] | None = None) -> dict[str, Any]:
    """The ``data`` node to evaluate or export ``checkpoint`` with.

    The checkpoint's own data settings win over the command's defaults; only what the user overrode on the
    command line (``data=...``, ``data.x=...``) replaces them, with an :class:`MTAWarning` for each value that
    differs from the checkpoint's. Without a stored config the command's ``data`` is used, with a warning.

    Args:
        cfg: the command's composed config.
        checkpoint: the checkpoint file.
        payload: its loaded content.
        overrides: the command-line overrides; None reads them from Hydra (none outside a Hydra run).
    """
    command_data = OmegaConf.to_container(cfg.data, resolve=True)
    assert isinstance(command_data, dict)
    stored = stored_run_config(checkpoint, payload)
    if stored is None or not isinstance(stored.get("data"), Mapping):
        warnings.warn(f"`{checkpoint}` carries no run config (not written by mta-train?): using the command's "
                      f"`data` settings (data_root={command_data.get('data_root')!r}).", MTAWarning, stacklevel=2)
        return command_data
    data = copy.deepcopy(dict(stored["data"]))
    for key in _data_override_keys(_task_overrides() if overrides is None else overrides):
        if key == "":
            if command_data != data:
                _warn_differs("data", data, command_data)
            data = copy.deepcopy(command_data)
            continue
        found, new = dotted_get(command_data, key)
        old_found, old = dotted_get(data, key)
        if found and (not old_found or old != new):
            _warn_differs(f"data.{key}", old if old_found else "<absent>", new)
            _assign(data, key, new)
        elif not found and old_found:  # `~data.key`: deleted on the command line
            _warn_differs(f"data.{key}", old, "<deleted>")
            _delete(data, key)
    return data


def _warn_differs(key: str, old: Any, new: Any) -> None:
    warnings.warn(f"`{key}` overridden: {new!r} instead of the checkpoint's {old!r}; the model is evaluated on "
                  "other data than it was trained with.", MTAWarning, stacklevel=3)


def _data_override_keys(overrides: Sequence[str]) -> list[str]:
    """``data.image_size=[96,54]`` -> ``image_size``; ``data=tod3cap`` -> ``""`` (the whole group)."""
    keys = []
    for override in overrides:
        key = override.split("=", 1)[0].lstrip("+~")
        if key == "data":
            keys.append("")
        elif key.startswith("data."):
            keys.append(key[len("data."):])
    return keys


def _task_overrides() -> list[str]:
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


def _assign(node: dict[str, Any], key: str, value: Any) -> None:
    *parents, last = key.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    node[last] = copy.deepcopy(value)


def _delete(node: dict[str, Any], key: str) -> None:
    *parents, last = key.split(".")
    for part in parents:
        node = node[part]
    node.pop(last, None)


def data_root_note(data: Mapping[str, Any]) -> str:
    """Where the data is, and whether it will be generated (for the log)."""
    root = Path(str(data.get("data_root")))
    exists = (root / str(data.get("version", "v1.0-trainval")) / "sample.json").is_file()
    if exists:
        return f"{root} (present)"
    if data.get("generate_if_missing"):
        return f"{root} (absent: generated with the checkpoint's generator settings)"
    return f"{root} (absent)"
