"""Load a trained reference module from a full Lightning checkpoint or an inference checkpoint.

A checkpoint written by ``mta-train`` holds no absolute path: the tokenizer is stored relative to the run folder
(``tokenizer``), and the run's config (``mta_run_config``, without ``paths``) says which data it was trained on.
Loading resolves both against the folder the checkpoint is in now, so a run folder copied elsewhere still loads.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mta_plugin.errors import DataFormatError

RUN_CONFIG_KEY = "mta_run_config"
"""Key of the run's config (plain dict, ``paths`` removed) inside checkpoints written by ``mta-train``."""


def run_dir_of(checkpoint: str | os.PathLike) -> Path:
    """The run folder of a checkpoint: ``<run>`` for ``<run>/checkpoints/x.ckpt``, else the file's folder."""
    path = Path(checkpoint).resolve()
    return path.parent.parent if path.parent.name == "checkpoints" else path.parent


def load_checkpoint_file(path: str | os.PathLike, allow_pickle: bool = False) -> dict[str, Any]:
    """``torch.load`` with ``weights_only=True`` unless the user allows pickle; a bad file is named for what it is.

    Raises:
        DataFormatError: the file is missing, truncated, not a PyTorch checkpoint, holds Python objects other
            than tensors and plain containers (only then is ``allow_pickle=true`` the hint), or lacks the
            ``state_dict`` / ``hyper_parameters`` that ``mta-train`` writes.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise DataFormatError(
            f"Expected a checkpoint file at `{path}`, found none. HINT: a relative path is read from the current "
            "directory; mta-train writes `<run>/checkpoints/last.ckpt` and `inference.ckpt`."
        )
    _check_container(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=not allow_pickle)
    except pickle.UnpicklingError as err:
        if allow_pickle:
            raise DataFormatError(
                f"Expected `{path}` to be a readable checkpoint, got an unpickling error: {_first_message_line(err)}"
            ) from None
        raise DataFormatError(
            f"Expected `{path}` to hold only tensors and plain containers (what mta-train writes), got Python "
            f"objects torch refuses to unpickle safely ({_first_message_line(err)}). HINT: a checkpoint of another "
            "tool; if you trust the file, pass `allow_pickle=true`."
        ) from None
    except Exception as err:
        raise DataFormatError(
            f"Expected `{path}` to be a complete PyTorch checkpoint, got one torch cannot read: "
            f"{type(err).__name__}: {_first_message_line(err)}. HINT: the file is probably truncated (a run killed "
            "while saving, an interrupted copy); use another checkpoint of the run, e.g. `last.ckpt`."
        ) from None
    if not isinstance(payload, dict) or "state_dict" not in payload:
        raise DataFormatError(f"Expected `{path}` to hold a dict with a `state_dict`, got {type(payload).__name__}. "
                              "HINT: not a Lightning or mta-train checkpoint.")
    if "hyper_parameters" not in payload:
        raise DataFormatError(f"Expected `{path}` to hold `hyper_parameters` (written by mta-train), found none")
    return payload


def _check_container(path: Path) -> None:
    """PyTorch checkpoints are zip archives: tell a truncated one from a foreign file before unpickling."""
    with path.open("rb") as handle:
        head = handle.read(4)
    if head != b"PK\x03\x04":
        raise DataFormatError(
            f"Expected `{path}` to be a PyTorch checkpoint (a zip archive), got a file starting with {head!r}. "
            "HINT: not a checkpoint, or saved by a torch older than 1.6 (`_use_new_zipfile_serialization=False`)."
        )
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise DataFormatError(
            f"Expected `{path}` to be a complete PyTorch checkpoint, got a truncated zip archive "
            f"({_first_message_line(err)}). HINT: a run killed while saving, or an interrupted copy; use another "
            "checkpoint of the run, e.g. `last.ckpt`."
        ) from None
    if bad is not None:
        raise DataFormatError(f"Expected `{path}` to be a complete PyTorch checkpoint, got a corrupt member `{bad}`")


def _first_message_line(err: BaseException) -> str:
    """The first line of ``err``'s message (its type's name when empty), at most 300 characters."""
    return (str(err).strip().splitlines() or [type(err).__name__])[0][:300]


def resolve_hparams(hparams: Mapping[str, Any], run_dir: str | os.PathLike | None) -> dict[str, Any]:
    """``hparams`` with a relative ``tokenizer`` folder made absolute against ``run_dir`` (where it was saved)."""
    resolved = dict(hparams)
    tokenizer = resolved.get("tokenizer")
    if run_dir is not None and isinstance(tokenizer, str) and tokenizer and not os.path.isabs(tokenizer):
        candidate = Path(run_dir) / tokenizer
        if candidate.exists():
            resolved["tokenizer"] = str(candidate)
    return resolved


def summarize_mismatch(expected: Mapping[str, Any], found: Mapping[str, Any], show: int = 5) -> str | None:
    """One paragraph on how a state dict ``found`` differs from the model's ``expected`` one (name -> shape).

    Returns None when both have the same keys and shapes; otherwise counts of missing, unexpected and
    wrongly shaped keys, each with its first ``show`` names, instead of one line per key.
    """
    missing = [k for k in expected if k not in found]
    unexpected = [k for k in found if k not in expected]
    shaped = [k for k in expected if k in found and tuple(expected[k]) != tuple(found[k])]
    parts = []
    if shaped:
        first = ", ".join(f"{k} {tuple(found[k])} vs {tuple(expected[k])}" for k in shaped[:show])
        parts.append(f"{len(shaped)} of {len(expected)} tensors have another shape (checkpoint vs model: {first}"
                     f"{', ...' if len(shaped) > show else ''})")
    if missing:
        parts.append(f"{len(missing)} model keys are missing ({', '.join(missing[:show])}"
                     f"{', ...' if len(missing) > show else ''})")
    if unexpected:
        parts.append(f"{len(unexpected)} checkpoint keys are unexpected ({', '.join(unexpected[:show])}"
                     f"{', ...' if len(unexpected) > show else ''})")
    return "; ".join(parts) or None


def shapes(state: Mapping[str, Any], skip_prefix: str | None = None) -> dict[str, tuple[int, ...]]:
    """name -> shape of the tensors of a state dict, leaving out keys under ``skip_prefix`` (e.g. ``mta.``)."""
    return {k: tuple(getattr(v, "shape", ())) for k, v in state.items()
            if skip_prefix is None or not k.startswith(skip_prefix)}


def load_reference_module(path: str | os.PathLike, allow_pickle: bool = False,
                          payload: Mapping[str, Any] | None = None) -> Any:
    """The bare :class:`ReferenceLitModule` of a checkpoint; MTA head keys (``mta.*``) are dropped.

    Raises:
        DataFormatError: the file is not a readable checkpoint, or its weights do not fit the model its own
            hyper-parameters describe (summarised: counts and the first few key names).
    """
    from mta_plugin.reference.lit import ReferenceLitModule

    payload = payload if payload is not None else load_checkpoint_file(path, allow_pickle)
    hparams = resolve_hparams(payload["hyper_parameters"], run_dir_of(path))
    module = ReferenceLitModule(**hparams)
    state = {k: v for k, v in payload["state_dict"].items() if not k.startswith("mta.")}
    problem = summarize_mismatch(shapes(module.state_dict()), shapes(state))
    if problem:
        raise DataFormatError(
            f"Expected the weights in `{path}` to fit the model its hyper-parameters describe, got: {problem}. "
            "HINT: was the file edited, or written by another version of the model?"
        )
    module.load_state_dict(state, strict=True)
    return module.eval()
