"""Read mmdet3d / BEVFormer info files (``nuscenes_infos_*.pkl``) without trusting pickle by default.

TOD3Cap and BEVFormer list the samples of a split in pickle files written by mmdet3d's converters.
Unpickling runs whatever code the file names, so this package never unpickles a data file unless
the caller passes ``allow_pickle=True``; and even then only plain containers and numpy arrays may be
rebuilt (a restricted unpickler): a file that asks for any other class or function is refused.

Two layouts are understood:

* mmdet3d < 1.1 and BEVFormer: ``{"infos": [{"token": ..., "scene_token": ..., ...}], "metadata": {...}}``;
* mmdet3d >= 1.1: ``{"data_list": [{"token": ..., ...}], "metainfo": {...}}``.
"""

from __future__ import annotations

import io
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mta_plugin.errors import DataFormatError

_ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset({
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("collections", "OrderedDict"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
    ("builtins", "slice"),
})
"""``(module, name)`` pairs an info file may ask the unpickler for: containers and numpy arrays only."""

PICKLE_SUFFIXES = (".pkl", ".pickle")


@dataclass
class InfoFile:
    """The samples listed in an info file.

    Attributes:
        path: The file read.
        infos: One dict per sample, as stored (``token`` is the nuScenes sample token).
        metadata: ``metadata`` / ``metainfo`` of the file (``{}`` when absent).
    """

    path: Path
    infos: list[dict[str, Any]]
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def sample_tokens(self) -> list[str]:
        """The sample token of each info, in file order."""
        return [info["token"] for info in self.infos]


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, handle: io.BufferedIOBase, path: Path) -> None:
        super().__init__(handle)
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _ALLOWED_GLOBALS:
            raise DataFormatError(
                f"Expected info file `{self._path}` to hold only containers and numpy arrays, got a "
                f"reference to `{module}.{name}`, which this reader refuses to load even with "
                "allow_pickle=True (unpickling it could run code)"
            )
        return super().find_class(module, name)


def is_pickle_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` looks like a pickle: a ``.pkl`` / ``.pickle`` name or a pickle protocol header."""
    path = Path(path)
    if path.suffix.lower() in PICKLE_SUFFIXES:
        return True
    try:
        with path.open("rb") as handle:
            head = handle.read(2)
    except OSError:
        return False
    return len(head) == 2 and head[0] == 0x80 and 2 <= head[1] <= 5


def read_info_file(path: str | os.PathLike[str], allow_pickle: bool = False) -> InfoFile:
    """Read an mmdet3d / BEVFormer info file.

    Args:
        path: The ``.pkl`` info file.
        allow_pickle: Must be ``True`` to read the file at all: pickle files can run code when
            loaded; pass it only for files you trust. Even then, only containers and numpy arrays
            are rebuilt.

    Raises:
        DataFormatError: If pickle is not allowed, the file is missing, truncated or asks for a
            class outside the allow-list, or it does not have one of the two known layouts.

    Example:
        >>> read_info_file("nuscenes_infos_temporal_val.pkl")  # doctest: +SKIP
        Traceback (most recent call last):
        mta_plugin.errors.DataFormatError: Refusing to unpickle ...
    """
    path = Path(path)
    if not allow_pickle:
        raise DataFormatError(
            f"Refusing to unpickle info file `{path}`: pickle files can run arbitrary code when "
            "loaded. HINT: pass allow_pickle=True only if you trust the file (only containers and "
            "numpy arrays are then rebuilt), or list the split's scenes in a splits JSON file."
        )
    if not path.is_file():
        raise DataFormatError(f"Expected info file `{path}` to exist, got no such file")
    try:
        with path.open("rb") as handle:
            data = _RestrictedUnpickler(handle, path).load()
    except DataFormatError:
        raise
    except Exception as err:  # truncated or corrupt: EOFError, UnpicklingError, ValueError, ...
        raise DataFormatError(
            f"Expected info file `{path}` to be a complete pickle, got {type(err).__name__}: {err} "
            "(truncated or corrupted file?)"
        ) from None
    return _check_layout(data, path)


def _check_layout(data: Any, path: Path) -> InfoFile:
    if isinstance(data, dict) and isinstance(data.get("infos"), list):
        infos, metadata = data["infos"], data.get("metadata") or {}
    elif isinstance(data, dict) and isinstance(data.get("data_list"), list):
        infos, metadata = data["data_list"], data.get("metainfo") or {}
    else:
        got = sorted(map(str, data)) if isinstance(data, dict) else type(data).__name__
        raise DataFormatError(
            f"Expected info file `{path}` to be a dict with a list `infos` (mmdet3d < 1.1, BEVFormer) "
            f"or `data_list` (mmdet3d >= 1.1), got {got}"
        )
    for index, info in enumerate(infos):
        if not isinstance(info, dict) or not isinstance(info.get("token"), str):
            raise DataFormatError(
                f"Expected info {index} of `{path}` to be a dict with a string `token` (the sample token), "
                f"got {type(info).__name__}"
            )
    return InfoFile(path, list(infos), dict(metadata) if isinstance(metadata, dict) else {})
