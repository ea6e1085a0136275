"""Small file helpers shared by the text encoders and the caption-embedding cache.

Every file is written atomically: the bytes go to a hidden temporary file in the
destination folder, are flushed to disk, and the temporary file is then moved
over the destination with :func:`os.replace`. Readers therefore see either the
old file or the complete new one, never a half-written file, also when several
processes (DDP ranks) write to the same folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mta_plugin.errors import MTAError

TEMP_PREFIX = ".tmp-"
_HASH_CHUNK = 1 << 20
_FILE_DIGESTS: dict[tuple[str, int, int], str] = {}


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + :func:`os.replace`).

    Args:
        path: Destination file; its folder must exist.
        data: The complete file content.

    Returns:
        The destination as a :class:`~pathlib.Path`.

    Example:
        >>> import tempfile, pathlib
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "hello.txt"
        >>> atomic_write_bytes(target, b"hi").read_bytes()
        b'hi'
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=TEMP_PREFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        # Never leave a temporary file behind, whatever interrupted the write.
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_json(path: str | os.PathLike[str], payload: Any) -> Path:
    """Serialise ``payload`` as UTF-8 JSON and write it atomically to ``path``."""
    text = json.dumps(payload, ensure_ascii=False, indent=1, sort_keys=True)
    return atomic_write_bytes(path, text.encode("utf-8"))


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file, memoised per (real path, size, mtime) within the process.

    Hashing the weights is how encoders derive a stable ``identity``; the memo
    keeps a second encoder object on the same weights from re-reading them.
    """
    real = os.path.realpath(path)
    stat = os.stat(real)
    memo_key = (real, stat.st_size, stat.st_mtime_ns)
    digest = _FILE_DIGESTS.get(memo_key)
    if digest is None:
        hasher = hashlib.sha256()
        with open(real, "rb") as handle:
            for chunk in iter(lambda: handle.read(_HASH_CHUNK), b""):
                hasher.update(chunk)
        digest = hasher.hexdigest()
        _FILE_DIGESTS[memo_key] = digest
    return digest


def check_captions(captions: Any, argument: str = "captions") -> list[str]:
    """Return ``captions`` as a list of ``str`` or raise a clear :class:`MTAError`.

    A bare string is rejected: it is a ``Sequence[str]`` of characters, which is
    never what the caller meant.

    Example:
        >>> check_captions(("a car", "a bus"))
        ['a car', 'a bus']
    """
    if isinstance(captions, (str, bytes)):
        raise MTAError(
            f"Expected `{argument}` to be a sequence of str, got a single {type(captions).__name__}"
            f" ({captions[:40]!r}); wrap it in a list"
        )
    if not isinstance(captions, Sequence):
        raise MTAError(
            f"Expected `{argument}` to be a sequence of str, got {type(captions).__name__}"
        )
    for index, caption in enumerate(captions):
        if not isinstance(caption, str):
            raise MTAError(
                f"Expected `{argument}` to be a sequence of str, got {type(caption).__name__} "
                f"at index {index}"
            )
    return list(captions)


def preview(items: Sequence[str], limit: int = 3, width: int = 60) -> str:
    """Format the first ``limit`` items for an error message, each cut to ``width`` characters."""
    shown = [item if len(item) <= width else item[: width - 3] + "..." for item in items[:limit]]
    more = f" and {len(items) - limit} more" if len(items) > limit else ""
    return ", ".join(repr(item) for item in shown) + more
