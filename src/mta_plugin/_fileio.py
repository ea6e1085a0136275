"""The one way mta_plugin writes a file: atomic, fsynced, honouring the umask.

Every file the plugin writes (dataset tables, ``results.json``, checkpoints, exports,
caption-cache shards, pictures) goes through this module:

1. the bytes go to a hidden temporary file in the destination folder
   (``.tmp-<name>-<random>``), so the final :func:`os.replace` never crosses a file system;
2. the temporary file is flushed and fsynced, then given the mode a plain ``open()``
   would give it (``0o666 & ~umask``: :func:`tempfile.mkstemp` makes it ``0o600``, which
   would lock a teammate out of a shared cache or run folder);
3. it is moved over the destination with :func:`os.replace` (readers see the old file
   or the complete new one, never half of it, also across processes and DDP ranks);
4. the folder is fsynced, so the rename itself survives a power cut.

An exception (or ``KeyboardInterrupt``) anywhere before step 3 removes the temporary
file and leaves the destination as it was. Folders are created with
``0o777 & ~umask``; nothing that stays is ever made with :func:`tempfile.mkdtemp`
(``0o700``). :func:`to_plain` is the one converter from OmegaConf containers and
dataclasses to plain Python.

Example:
    >>> import pathlib, tempfile
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> atomic_write_json(folder / "a.json", {"b": 1}).read_text()
    '{"b": 1}'
    >>> with atomic_open(folder / "c.txt") as handle:
    ...     _ = handle.write("hello")
    >>> (folder / "c.txt").read_text()
    'hello'
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import secrets
import shutil
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

from mta_plugin.errors import MTAConfigError, MTAError

TEMP_PREFIX = ".tmp-"
"""Prefix of every temporary file or folder this module creates (stale ones can be swept)."""

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows.

    Linux reports it in ``/proc/self/status``; elsewhere it is read by setting and
    restoring it under a lock (the only portable way in Python).

    Example:
        >>> old = os.umask(0o027)
        >>> oct(current_umask())
        '0o27'
        >>> _ = os.umask(old)
    """
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def file_mode() -> int:
    """Mode of a new file under the current umask (``0o644`` under umask ``022``)."""
    return 0o666 & ~current_umask()


def dir_mode() -> int:
    """Mode of a new folder under the current umask (``0o755`` under umask ``022``)."""
    return 0o777 & ~current_umask()


def make_dirs(path: str | os.PathLike[str]) -> Path:
    """Create ``path`` and its parents like ``mkdir -p`` (modes from the umask); return it."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    return path


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Flush a folder's entry table to disk, so a rename inside it is durable.

    File systems or platforms that cannot open a folder (Windows) are skipped: there
    the rename is as durable as the OS makes it.
    """
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def _temp_name(path: Path) -> str:
    return f"{TEMP_PREFIX}{path.name}-{secrets.token_hex(4)}"


def commit_file(tmp: str | os.PathLike[str], path: str | os.PathLike[str]) -> Path:
    """Move a complete file ``tmp`` onto ``path`` durably: fsync, umask mode, replace, fsync the folder.

    For files another library wrote (``save_pretrained`` into a staging folder); ``tmp``
    must be on the same file system as ``path``.
    """
    tmp, path = Path(tmp), Path(path)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.chmod(tmp, file_mode())
    os.replace(tmp, path)
    fsync_dir(path.parent)
    return path


def fsync_tree(folder: str | os.PathLike[str]) -> None:
    """fsync every file and folder under ``folder`` (before a staged folder is renamed into place).

    Files written plainly inside a staging folder (images of a dataset) get their
    durability here, in one pass, instead of one temporary file each.
    """
    for current, _, files in os.walk(folder):
        for name in files:
            fd = os.open(os.path.join(current, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(current)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` for a writer that wants a file name.

    For writers such as ``torch.onnx.export``, ``safetensors.torch.save_file`` or
    ``fig.savefig``: write the complete file to the yielded path; on a clean exit it is
    fsynced, given the umask mode and moved onto ``path``. On an exception, the
    temporary file is removed and ``path`` keeps its old content (or stays absent).

    Args:
        path: The final file; its folder is created if missing.

    Raises:
        MTAConfigError: If the writer left no file at the yielded path.
    """
    path = Path(path)
    make_dirs(path.parent)
    tmp = path.parent / _temp_name(path)
    try:
        yield tmp
        if not tmp.is_file():
            raise MTAConfigError(f"Expected the writer of `{path}` to write a file, got none at `{tmp}`")
        commit_file(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path`` for streaming writes; it replaces ``path`` on success.

    Use it for ``torch.save(obj, handle)``, ``json.dump``, PNG writers and anything else
    that writes to an open file. The file only appears at ``path`` when the ``with``
    block ends without an exception, complete and with the umask's mode.

    Args:
        path: The final file; its folder is created if missing.
        mode: ``"w"`` for UTF-8 text or ``"wb"`` for bytes.

    Raises:
        ValueError: If ``mode`` is not ``"w"`` or ``"wb"``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"Expected `mode` to be 'w' or 'wb', got {mode!r}")
    with atomic_path(path) as tmp:
        encoding = "utf-8" if mode == "w" else None
        with open(tmp, mode, encoding=encoding) as handle:
            yield handle


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path`` as a :class:`~pathlib.Path`."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` as UTF-8 to ``path`` atomically; returns ``path``."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def json_ready(value: Any, *, strict: bool = False, what: str = "value") -> Any:
    """A copy of ``value`` that :func:`json.dumps` writes as strict JSON (no ``NaN`` / ``Infinity`` token).

    Mappings become ``dict`` (keys other than ``str``, numbers, ``bool`` and ``None`` become ``str``), lists
    and tuples become ``list``, path-like objects ``str``, and anything with ``tolist()`` (tensors, NumPy
    arrays and scalars) its ``tolist()``, recursively; other values are kept (``json.dumps`` raises
    ``TypeError`` for what it cannot encode).

    Args:
        value: Anything.
        strict: Refuse a non-finite float (NaN, ±inf). Otherwise it becomes ``None`` (``null``).
        what: The name used in the error message, e.g. ``"results.json"``.

    Raises:
        MTAError: With ``strict``, for a non-finite float; the message names its key path.

    Example:
        >>> json_ready({"mAP": float("nan"), "boxes": (1, 2.5)})
        {'mAP': None, 'boxes': [1, 2.5]}
    """
    return _json_ready(value, strict, what, ())


def _json_ready(value: Any, strict: bool, what: str, where: tuple[Any, ...]) -> Any:
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        if strict:
            key_path = "".join(f"[{key!r}]" for key in where)
            raise MTAError(f"Expected finite numbers in `{what}`, got {value} at {what}{key_path}")
        return None
    if value is None or isinstance(value, (str, bool, int)):
        return value
    if isinstance(value, Mapping):
        return {(k if k is None or isinstance(k, (str, bool, int, float)) else str(k)):
                _json_ready(v, strict, what, (*where, k)) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v, strict, what, (*where, i)) for i, v in enumerate(value)]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if callable(getattr(value, "tolist", None)):
        return _json_ready(value.tolist(), strict, what, where)
    return value


def atomic_write_json(
    path: str | os.PathLike[str],
    value: Any,
    *,
    strict: bool = False,
    indent: int | None = None,
    sort_keys: bool = False,
    ensure_ascii: bool = True,
    newline: bool = False,
) -> Path:
    """Write ``value`` as strict JSON to ``path`` atomically; returns ``path``. The one JSON writer.

    ``value`` goes through :func:`json_ready` (tensors, paths and tuples become JSON values; a non-finite
    float becomes ``null``, or is refused with ``strict``) and is serialised completely before the file is
    opened, so a value that JSON cannot encode raises ``TypeError`` (or, with ``strict``, a non-finite
    float :class:`~mta_plugin.errors.MTAError` naming its key path) and leaves no file and no temporary file.

    Args:
        path: The final file; its folder is created if missing.
        value: What to write.
        strict: Refuse NaN / ±inf instead of writing ``null``: for files whose readers take only finite numbers.
        indent: As :func:`json.dumps`.
        sort_keys: As :func:`json.dumps`.
        ensure_ascii: As :func:`json.dumps`.
        newline: End the file with a newline.
    """
    text = json.dumps(json_ready(value, strict=strict, what=Path(path).name), indent=indent,
                      sort_keys=sort_keys, ensure_ascii=ensure_ascii, allow_nan=False)
    return atomic_write_text(path, text + "\n" if newline else text)


def make_staging_dir(parent: str | os.PathLike[str], name: str) -> Path:
    """A new hidden folder in ``parent`` (modes from the umask), to build a folder that is then renamed.

    :func:`tempfile.mkdtemp` would make it ``0o700``, and a folder moved into place
    keeps that mode: the reason this exists.
    """
    parent = make_dirs(parent)
    while True:
        candidate = parent / _temp_name(Path(name))
        try:
            candidate.mkdir()
        except FileExistsError:  # pragma: no cover - 32 random bits collided
            continue
        return candidate


@contextlib.contextmanager
def staging_dir(parent: str | os.PathLike[str], name: str) -> Iterator[Path]:
    """:func:`make_staging_dir` that is removed (with whatever is left in it) on exit."""
    folder = make_staging_dir(parent, name)
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def to_plain(value: Any, *, strict: bool = False, what: str = "value") -> Any:
    """A plain-Python copy of a config value: OmegaConf containers, dataclasses, mappings, paths.

    OmegaConf ``DictConfig`` / ``ListConfig`` are converted with interpolations resolved,
    dataclass instances become dicts, mappings become ``dict``, lists and tuples become
    ``list``, path-like objects become ``str``, recursively. omegaconf is imported only
    when such a container is met.

    Args:
        value: Anything.
        strict: Refuse values that are none of the above nor a ``str``, ``int``, ``float``,
            ``bool`` or ``None`` (for configs that go to JSON). Otherwise they are kept as is.
        what: The name used in the error message, e.g. ``"build config"``.

    Raises:
        MTAConfigError: With ``strict``, for a value JSON cannot hold.

    Example:
        >>> import dataclasses, pathlib
        >>> @dataclasses.dataclass
        ... class Box:
        ...     size: tuple = (1, 2)
        ...     where: pathlib.Path = pathlib.Path("/tmp")
        >>> to_plain({"box": Box()})
        {'box': {'size': [1, 2], 'where': '/tmp'}}
    """
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    if type(value).__module__.startswith("omegaconf"):
        from omegaconf import OmegaConf

        if OmegaConf.is_config(value):
            value = OmegaConf.to_container(value, resolve=True)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {k if isinstance(k, str) else str(k): to_plain(v, strict=strict, what=what)
                for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v, strict=strict, what=what) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if strict:
        raise MTAConfigError(
            f"Expected `{what}` to hold plain values (numbers, strings, lists, mappings), got "
            f"{type(value).__name__}: {value!r:.60}"
        )
    return value


__all__ = [
    "TEMP_PREFIX",
    "atomic_open",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "commit_file",
    "current_umask",
    "dir_mode",
    "file_mode",
    "fsync_dir",
    "fsync_tree",
    "json_ready",
    "make_dirs",
    "make_staging_dir",
    "staging_dir",
    "to_plain",
]
