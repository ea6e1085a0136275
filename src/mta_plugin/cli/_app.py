"""The shell every ``mta-*`` command runs in: Hydra parsing, clean errors, and a run folder that says how it ended.

This module imports neither torch nor Lightning: ``mta-train --help`` only needs Hydra, and the heavy imports
happen inside the command, after Hydra has parsed the arguments.
"""

from __future__ import annotations

import datetime as _dt
import os
import socket
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from mta_plugin._fileio import atomic_open, atomic_write_json
from mta_plugin.errors import MTAError

STATUS_FILE = "status.json"
FAILED_FILE = "FAILED"
RUN_JSON: dict[str, Any] = {"indent": 2, "sort_keys": True, "newline": True}
"""How the JSON files of a run folder are written (``status.json``, ``results.json``, ``export.json``):
:func:`~mta_plugin._fileio.atomic_write_json` keywords; a NaN metric is written as ``null``."""


def run_reported(cfg: DictConfig, command: str, run: Callable[[DictConfig], Any]) -> Any:
    """``run(cfg)``; on failure mark the run folder failed, print message and hint, and exit with status 1.

    Only ``HYDRA_FULL_ERROR=1`` lets the exception (and its traceback) through, as Hydra itself does.
    """
    out = _run_dir(cfg)
    if out is not None:
        write_status(out, "running", command=command, pid=os.getpid(), host=socket.gethostname())
    try:
        result = run(cfg)
    except KeyboardInterrupt:
        if out is not None:
            write_status(out, "interrupted", command=command)
        raise
    except Exception as err:
        if out is not None:
            mark_failed(out, command, err)
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(format_error(command, err), file=sys.stderr)
        sys.exit(1)
    if out is not None:
        write_status(out, "completed", command=command)
    return result


def format_error(command: str, err: BaseException) -> str:
    """The lines a user sees: ``<command>: error: <message>``, the ``HINT:`` on its own line, then where to look.

    Errors of the plugin (:class:`~mta_plugin.errors.MTAError`) are the user's to fix and need no traceback;
    anything else names its type and says how to get the traceback.
    """
    text = str(err).strip() or type(err).__name__
    message, _, hint = text.partition("HINT:")
    lines = [f"{command}: error: {message.strip()}"]
    if hint.strip():
        lines.append(f"HINT: {hint.strip()}")
    if not isinstance(err, MTAError):
        lines[0] = f"{command}: error: {type(err).__name__}: {message.strip()}"
        lines.append("Set HYDRA_FULL_ERROR=1 for the full traceback.")
    return "\n".join(lines)


def write_status(out: Path, status: str, **extra: Any) -> Path:
    """Write ``status.json`` (``running`` | ``completed`` | ``failed`` | ``interrupted``) into the run folder."""
    out.mkdir(parents=True, exist_ok=True)
    payload = {"status": status, "time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), **extra}
    return atomic_write_json(out / STATUS_FILE, payload, **RUN_JSON)


def mark_failed(out: Path, command: str, err: BaseException) -> None:
    """Record a failed run: ``status.json`` with the error, and a ``FAILED`` file no listing can miss."""
    error = f"{type(err).__name__}: {err}"
    write_status(out, "failed", command=command, error=error,
                 traceback="".join(traceback.format_exception(type(err), err, err.__traceback__))[-4000:])
    with atomic_open(out / FAILED_FILE, "w") as handle:
        handle.write(f"{command} failed: {error}\n")


def _run_dir(cfg: DictConfig) -> Path | None:
    """This run's folder (``paths.output_dir``), or None when the config has none or it cannot be resolved."""
    try:
        value = cfg.paths.output_dir
    except Exception:  # no `paths` group, or `${hydra:...}` outside a Hydra run
        return None
    return Path(value) if value else None
