"""Load a trained reference module from a full Lightning checkpoint or an inference checkpoint."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from mta_plugin.errors import DataFormatError


def load_checkpoint_file(path: str | os.PathLike, allow_pickle: bool = False) -> dict[str, Any]:
    """``torch.load`` with ``weights_only=True`` unless the user explicitly allows pickle."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"Expected a checkpoint file at `{path}`, found none")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=not allow_pickle)
    except Exception as err:
        hint = "" if allow_pickle else " If you trust this file and it needs pickle, pass `allow_pickle=true`."
        raise DataFormatError(f"Could not read checkpoint `{path}`: {type(err).__name__}: {err}.{hint}") from None
    if not isinstance(payload, dict) or "state_dict" not in payload:
        raise DataFormatError(f"Expected `{path}` to hold a dict with a `state_dict`, got {type(payload).__name__}")
    if "hyper_parameters" not in payload:
        raise DataFormatError(f"Expected `{path}` to hold `hyper_parameters` (written by mta-train), found none")
    return payload


def load_reference_module(path: str | os.PathLike, allow_pickle: bool = False) -> Any:
    """The bare :class:`ReferenceLitModule` of a checkpoint; MTA head keys (``mta.*``) are dropped."""
    from mta_plugin.reference.lit import ReferenceLitModule

    payload = load_checkpoint_file(path, allow_pickle)
    hparams = dict(payload["hyper_parameters"])
    module = ReferenceLitModule(**hparams)
    state = {k: v for k, v in payload["state_dict"].items() if not k.startswith("mta.")}
    missing, unexpected = module.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise DataFormatError(
            f"Checkpoint `{path}` does not fit the model it describes: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}"
        )
    return module.eval()
