"""Small helpers shared by the text encoders and the caption-embedding cache.

Files are written through :mod:`mta_plugin._fileio` (atomic, fsynced, honouring the umask).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from typing import Any

from mta_plugin.errors import MTAError

_HASH_CHUNK = 1 << 20
_FILE_DIGESTS: dict[tuple[str, int, int], str] = {}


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
