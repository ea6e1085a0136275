"""Initialise a module from another run's checkpoint (``model.init_from``): TOD3Cap's stage 2 from stage 1.

TOD3Cap trains in two stages: the detector alone, then detector + captioner starting from the
stage-1 detector. :func:`init_from_checkpoint` loads the matching weights of a checkpoint written
by ``mta-train`` (a full Lightning checkpoint such as ``last.ckpt`` or the ``inference.ckpt``, both
``{"state_dict": ...}``; a bare state dict also works) into a freshly built module:

* only keys under ``modules`` (module paths relative to the module, e.g. ``stack.img_backbone``;
  ``None``: every key) are taken from the checkpoint;
* keys of the module the checkpoint lacks stay as initialised (``missing``), checkpoint keys the
  module lacks are not loaded (``unexpected``, e.g. ``mta.*`` heads of an MTA run); both are counted,
  logged and returned for ``results.json``;
* a key present on both sides with different shapes is refused with a summary of every mismatch,
  before anything is copied (a half-loaded model is worse than none).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mta_plugin.errors import DataFormatError, MTAConfigError, ShapeError

log = logging.getLogger("mta_plugin")

PREVIEW = 5  # keys shown per list in the log and in errors


def read_state_dict(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint file, read with ``weights_only=True`` (no pickle).

    Raises:
        DataFormatError: no file, unreadable, or no tensors in ``state_dict`` / at the top level.
    """
    file = Path(path)
    if not file.is_file():
        raise DataFormatError(f"Expected `model.init_from` to be a checkpoint file, got {str(file)!r} (no such file)")
    try:
        payload = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for truncated or foreign files
        raise DataFormatError(
            f"Expected `model.init_from` {str(file)!r} to be a torch checkpoint, got {type(err).__name__}: {err}"
        ) from None
    state = payload.get("state_dict", payload) if isinstance(payload, Mapping) else None
    if not isinstance(state, Mapping) or not state or not all(torch.is_tensor(v) for v in state.values()):
        raise DataFormatError(
            f"Expected `model.init_from` {str(file)!r} to hold a `state_dict` of tensors (a checkpoint written by "
            f"mta-train), got {type(payload).__name__}"
        )
    return dict(state)


def _selected(keys: Sequence[str], modules: Sequence[str] | None) -> list[str]:
    if modules is None:
        return list(keys)
    return [k for k in keys if any(k == m or k.startswith(m + ".") for m in modules)]


def _check_modules(module: nn.Module, modules: Sequence[str] | None) -> list[str] | None:
    if modules is None:
        return None
    if isinstance(modules, str) or not all(isinstance(m, str) and m for m in modules):
        raise MTAConfigError(f"Expected `model.init_from_modules` to be a list of module paths, got {modules!r}")
    known = dict(module.named_modules())
    unknown = [m for m in modules if m not in known]
    if unknown:
        top = sorted(name for name in known if name and "." not in name)
        raise MTAConfigError(
            f"Expected `model.init_from_modules` to name modules of {type(module).__name__}, got unknown {unknown}. "
            f"HINT: top-level modules are {top}; use dotted paths such as 'stack.img_backbone'."
        )
    return list(modules)


def _preview(keys: Sequence[str]) -> str:
    shown = ", ".join(keys[:PREVIEW])
    return f"{shown}, ... ({len(keys)} in all)" if len(keys) > PREVIEW else shown


def init_from_checkpoint(
    module: nn.Module, path: str | os.PathLike[str], modules: Sequence[str] | None = None
) -> dict[str, Any]:
    """Copy the checkpoint's weights under ``modules`` into ``module``; return what was loaded and what was not.

    Args:
        module: the freshly built module (its own keys, e.g. ``stack.*`` of the reference LightningModule).
        path: checkpoint file (``{"state_dict": ...}`` or a bare state dict).
        modules: module paths whose keys are loaded; ``None`` loads every key the two share.

    Returns:
        ``{"path", "modules", "loaded", "missing", "unexpected"}``: ``loaded`` is a count, ``missing`` the
        module's selected keys absent from the checkpoint, ``unexpected`` the checkpoint's keys (selected)
        the module does not have; both lists sorted.

    Raises:
        ShapeError: a shared key has different shapes (all mismatches listed, nothing loaded).
        MTAConfigError: ``modules`` names a module that does not exist, or no key is shared.
        DataFormatError: the file is not a readable checkpoint.

    Example:
        >>> import tempfile
        >>> src, dst = nn.Sequential(nn.Linear(2, 2)), nn.Sequential(nn.Linear(2, 2), nn.Linear(2, 1))
        >>> path = Path(tempfile.mkdtemp()) / "a.ckpt"; torch.save({"state_dict": src.state_dict()}, path)
        >>> report = init_from_checkpoint(dst, path)
        >>> report["loaded"], report["missing"], report["unexpected"]
        (2, ['1.bias', '1.weight'], [])
    """
    selected_modules = _check_modules(module, modules)
    state = read_state_dict(path)
    own = module.state_dict()
    wanted = _selected(sorted(own), selected_modules)
    given = _selected(sorted(state), selected_modules)
    shared = [k for k in wanted if k in state]
    mismatched = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                  for k in shared if state[k].shape != own[k].shape]
    if not shared:
        raise MTAConfigError(
            f"Expected `model.init_from` {str(path)!r} to share weights with the model under "
            f"{selected_modules or 'any module'}, got none (checkpoint keys: {_preview(sorted(state))})"
        )
    if mismatched:
        raise ShapeError(
            f"Expected the weights of `model.init_from` {str(path)!r} to have the model's shapes, got "
            f"{len(mismatched)} mismatches: {_preview(mismatched)}. HINT: the two runs differ in architecture or "
            "vocabulary (tokenizer); restrict `model.init_from_modules` to the modules that match."
        )
    with torch.no_grad():
        module.load_state_dict({k: state[k] for k in shared}, strict=False)
    report = {
        "path": str(path),
        "modules": selected_modules,
        "loaded": len(shared),
        "missing": [k for k in wanted if k not in state],
        "unexpected": [k for k in given if k not in own],
    }
    _log_report(report)
    return report


def _log_report(report: Mapping[str, Any]) -> None:
    log.info("init_from %s: loaded %d tensors (modules: %s)", report["path"], report["loaded"],
             report["modules"] or "all")
    for kind in ("missing", "unexpected"):
        keys = report[kind]
        if keys:
            log.warning("init_from %s: %d %s keys: %s", report["path"], len(keys), kind, _preview(keys))
