"""JSON loading for the data readers, with errors that name the file.

Files are written through :func:`mta_plugin._fileio.atomic_write_json`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from mta_plugin.data.info_files import is_pickle_file
from mta_plugin.errors import DataFormatError

__all__ = ["load_json"]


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
