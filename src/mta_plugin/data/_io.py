"""Small file helpers shared by the readers and writers: JSON loading and atomic writes."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from mta_plugin.data.info_files import is_pickle_file
from mta_plugin.errors import DataFormatError


def load_json(path: str | os.PathLike[str], what: str = "file") -> Any:
    """Read a JSON file, turning every failure into a :class:`DataFormatError` naming the file.

    Args:
        path: The file to read.
        what: A short description used in messages, e.g. ``"nuScenes table"``.

    Returns:
        The decoded JSON value.

    Raises:
        DataFormatError: If the file is missing, unreadable, a pickle, not UTF-8 or not valid
            JSON (a truncated download, for example).
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"Expected {what} `{path}` to exist, got no such file")
    if is_pickle_file(path):
        raise DataFormatError(
            f"Expected {what} `{path}` to be JSON, got a pickle file; data files are never unpickled "
            "(pickle can run code). HINT: for an mmdet3d / BEVFormer info file use "
            "`mta_plugin.data.read_info_file(path, allow_pickle=True)` if you trust it."
        )
    try:
        with path.open("r", encoding="utf-8") as handle:
            return json.load(handle)
    except json.JSONDecodeError as err:
        raise DataFormatError(
            f"Expected {what} `{path}` to be valid JSON, got a decode error at line {err.lineno} "
            f"column {err.colno}: {err.msg} (truncated or corrupted file?)"
        ) from err
    except (OSError, UnicodeDecodeError) as err:
        raise DataFormatError(
            f"Expected {what} `{path}` to be a readable UTF-8 file, got {err}"
        ) from err


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path`` and move it onto ``path`` only on success.

    A crash or exception inside the ``with`` block leaves ``path`` untouched (either absent
    or with its previous content) and removes the temporary file.

    Args:
        path: The final file.
        mode: ``"w"`` for text (UTF-8) or ``"wb"`` for bytes.

    Example:
        >>> import tempfile, pathlib
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
        >>> with atomic_open(target) as f:
        ...     _ = f.write("hello")
        >>> target.read_text()
        'hello'
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"Expected `mode` to be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        encoding = "utf-8" if mode == "w" else None
        with os.fdopen(fd, mode, encoding=encoding) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise


def write_json_atomic(path: str | os.PathLike[str], value: Any, indent: int | None = None) -> None:
    """Write ``value`` as JSON to ``path`` atomically (temp file in the same folder, then
    ``os.replace``)."""
    with atomic_open(path, "w") as handle:
        json.dump(value, handle, indent=indent)
