"""Resumable sweeps: a re-run of the same ``mta-train -m ... hydra.sweep.dir=X`` skips the runs that finished.

Before a run of a multirun (``-m``) starts, its folder (``paths.output_dir``, i.e. ``<sweep dir>/<subdir>``) is
looked at, and with ``skip_completed: true`` (the default):

* **completed**: ``status.json`` says ``completed``, ``results.json`` is there, and the stored ``config.yaml``
  equals the config about to run (see :func:`config_differences` for what is left out of the comparison): the run
  is **skipped**, with a log line, and its ``results.json`` is returned; no file mta-train wrote is touched (Hydra
  itself has already rewritten ``.hydra/*.yaml`` with the same overrides and appended to the job's ``.log``);
* **completed with another config**: an error naming the differing keys, never a silent reuse. HINT: a new
  ``hydra.sweep.dir``, or ``skip_completed=false`` to redo the run;
* **anything else** with content (status ``running``/``interrupted``/``failed``, no ``results.json``, or files
  without a ``status.json``): the folder is **moved aside**, renamed to ``<run>.<interrupted|failed>-<UTC time>``
  (never deleted), and the run is redone from scratch in a fresh folder. A ``running`` status whose process is
  still alive on this host is an error instead (two sweeps writing one folder);
* a folder that holds only what Hydra just wrote (``.hydra/``, ``*.log``): a new run, nothing to do.

With ``skip_completed: false`` a completed run is moved aside too (``<run>.replaced-<time>``) and redone. A single
run (no ``-m``) writes a new time-stamped folder as before and none of this applies. ``mta-compare`` ignores the
folders set aside (:func:`is_set_aside`) and says how many it ignored.

For a sweep whose arms may change later, name the run folders by their overrides
(``hydra.sweep.subdir: mta=${hydra:runtime.choices.mta},seed=${seed}``, as ``experiment=compare`` does): with the
default ``subdir = job number`` an added arm shifts the numbers, which the config check then refuses.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import re
import shutil
import socket
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from mta_plugin.errors import MTAConfigError, MTAError

log = logging.getLogger("mta_plugin")

SET_ASIDE = re.compile(r"\.(interrupted|failed|replaced)-\d{8}T\d{6}Z(-\d+)?$")
"""The name suffix of a run folder moved aside by a resumed sweep: ``<run>.interrupted-20250101T120000Z``."""
HYDRA_OWN = (".hydra",)
IGNORED_KEYS = ("paths.output_dir", "skip_completed", "stages.used")
"""Config keys left out of the comparison: the run folder's absolute path (a sweep folder moved or reached from
another directory is the same sweep), the resume switch itself, and the stage folders ``prepare_stages`` fills in."""
STAGE_KEYS = {"detector": ("model.init_from", "model.init_from_modules"), "caption_lm": ("model.stack.llm_path",)}
"""Keys that ``prepare_stages`` sets from ``stages.used`` after the config is composed (stage settings are compared
through ``stages.*`` itself)."""


def is_set_aside(path: Path) -> bool:
    """Whether ``path`` is a run folder moved aside by a resumed sweep (:data:`SET_ASIDE`)."""
    return SET_ASIDE.search(path.name) is not None


def run_resumable(cfg: DictConfig, command: str, run: Callable[[DictConfig], Any]) -> Any:
    """``run_reported(cfg, command, run)``, unless :func:`previous_results` finds this run completed.

    An error of the check (a completed run with another config, a folder still in use) is printed as
    ``run_reported`` prints errors and exits with status 1, without marking the folder failed.
    """
    from mta_plugin.cli._app import format_error, run_reported

    try:
        done = previous_results(cfg, command)
    except Exception as err:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(format_error(command, err), file=sys.stderr)
        sys.exit(1)
    if done is not None:
        return done
    return run_reported(cfg, command, run)


def previous_results(cfg: DictConfig, command: str) -> dict[str, Any] | None:
    """The stored results of this multirun job when it completed with the same config, else None (after moving an
    unfinished or replaced folder aside). Single runs, spawned DDP ranks and configs without a run folder: None.

    Raises:
        MTAConfigError: a completed run whose stored config differs (or cannot be read), or a bad
            ``skip_completed``.
        MTAError: the folder's run is still running in a live process on this host.
    """
    if not _in_multirun() or os.environ.get("LOCAL_RANK", "0") != "0" or os.environ.get("RANK", "0") != "0":
        return None
    from mta_plugin.cli._validate import _check_value

    skip = cfg.get("skip_completed", True)
    _check_value("skip_completed", skip, bool)
    out = Path(str(cfg.paths.output_dir))
    status = _read_status(out)
    results = _read_results(out)
    if status.get("status") == "completed" and results is not None:
        if not skip:
            _move_aside(out, "replaced")
            return None
        differences = config_differences(_stored_config(out), _current_config(cfg))
        if differences:
            shown = "; ".join(differences[:8]) + (f"; and {len(differences) - 8} more" if len(differences) > 8 else "")
            raise MTAConfigError(
                f"Expected the completed run in {out} to have the config about to run, got {len(differences)} "
                f"differing key(s): {shown}. HINT: resume a sweep with its own config; for a new one pass a new "
                "hydra.sweep.dir, or skip_completed=false to move the earlier run aside and redo it"
            )
        log.info("%s: skipping %s: completed (%s) with the same config; its results.json is reused "
                 "(skip_completed=false redoes it)", command, out, status.get("time", "time unknown"))
        return results
    if status.get("status") == "running":
        _refuse_live(out, status)
    if status or _has_content(out):
        _move_aside(out, "failed" if status.get("status") == "failed" else "interrupted")
    return None


def config_differences(stored: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """``key: stored → current`` for every dotted key whose value differs, :data:`IGNORED_KEYS` and the
    :data:`STAGE_KEYS` of the stored run's ``stages.used`` left out; a key on one side only counts."""
    used = (stored.get("stages") or {}).get("used") if isinstance(stored.get("stages"), Mapping) else None
    ignored = set(IGNORED_KEYS)
    for stage in used or {}:
        ignored.update(STAGE_KEYS.get(stage, ()))
    old, new = _flatten(stored), _flatten(current)
    missing = object()
    lines = []
    for key in sorted(set(old) | set(new)):
        if key in ignored or any(key.startswith(k + ".") for k in ignored):
            continue
        a, b = old.get(key, missing), new.get(key, missing)
        if a != b:
            lines.append(f"`{key}`: {_short(a, missing)} → {_short(b, missing)}")
    return lines


def _short(value: Any, missing: object) -> str:
    text = "<absent>" if value is missing else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, Mapping) and node:
        out: dict[str, Any] = {}
        for key, value in node.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: node}


def _current_config(cfg: DictConfig) -> dict[str, Any]:
    """The config as ``mta-train`` stores it (``config.yaml``: resolved YAML), read back the same way."""
    import yaml

    return yaml.safe_load(OmegaConf.to_yaml(cfg, resolve=True)) or {}


def _stored_config(out: Path) -> dict[str, Any]:
    import yaml

    path = out / "config.yaml"
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise MTAConfigError(
            f"Expected the completed run in {out} to hold its config.yaml, got {err}. HINT: without it the run "
            "cannot be matched; pass skip_completed=false to redo it, or a new hydra.sweep.dir"
        ) from None
    if not isinstance(data, dict):
        raise MTAConfigError(f"Expected {path} to hold a mapping, got {type(data).__name__}")
    return data


def _in_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def _read_status(out: Path) -> dict[str, Any]:
    from mta_plugin.cli._app import STATUS_FILE

    path = out / STATUS_FILE
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {"status": "unreadable"}
    return data if isinstance(data, dict) else {"status": "unreadable"}


def _read_results(out: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((out / "results.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _has_content(out: Path) -> bool:
    """Anything in the folder beyond what Hydra writes before the task starts (``.hydra/``, the job's ``.log``)."""
    if not out.is_dir():
        return False
    return any(p.name not in HYDRA_OWN and not (p.suffix == ".log" and p.is_file()) for p in out.iterdir())


def _refuse_live(out: Path, status: Mapping[str, Any]) -> None:
    pid, host = status.get("pid"), status.get("host")
    if not isinstance(pid, int) or host != socket.gethostname() or pid == os.getpid():
        return
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return
    except PermissionError:
        pass  # alive, another user's
    raise MTAError(
        f"Expected the run in {out} to be finished or stopped, got status `running` from process {pid} on this "
        "host, which is alive. HINT: two sweeps are writing one folder; wait for it, or stop it first (if that "
        "process is not mta-train, delete the folder's status.json)"
    )


def _move_aside(out: Path, label: str) -> Path:
    """Rename ``out`` to ``<out>.<label>-<UTC time>`` and give the run a fresh ``out`` with Hydra's ``.hydra/``.

    The log handlers writing into ``out`` are closed first; they reopen the same path, in the fresh folder, at
    their next record.
    """
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    aside = out.with_name(f"{out.name}.{label}-{stamp}")
    count = 0
    while aside.exists():
        count += 1
        aside = out.with_name(f"{out.name}.{label}-{stamp}-{count}")
    _close_log_files_in(out)
    os.rename(out, aside)
    out.mkdir()
    for name in HYDRA_OWN:  # written by Hydra for this very job, just before the task started
        if (aside / name).is_dir():
            shutil.copytree(aside / name, out / name)
    log.warning("moved the unfinished run folder %s aside to %s (%s); the run starts again from scratch",
                out, aside.name, label)
    return aside


def _close_log_files_in(folder: Path) -> None:
    loggers = [logging.getLogger()] + [lg for lg in logging.Logger.manager.loggerDict.values()
                                       if isinstance(lg, logging.Logger)]
    root = folder.resolve()
    for logger in loggers:
        for handler in logger.handlers:
            if isinstance(handler, logging.FileHandler) and root in Path(handler.baseFilename).resolve().parents:
                handler.close()
