"""Scene split files: ``{"train": [scene names], "val": [...]}``.

The datamodule reads splits from such a JSON file and never hard-codes them. For the real
nuScenes the official split lives in nuscenes-devkit (``nuscenes.utils.splits``,
``create_splits_scenes``); write it once with :func:`write_official_splits` (needs
``pip install nuscenes-devkit``) or by hand::

    from nuscenes.utils.splits import create_splits_scenes
    import json
    s = create_splits_scenes()
    json.dump({"train": s["train"], "val": s["val"]}, open("splits.json", "w"))

For ``v1.0-mini`` the devkit's ``mini_train`` / ``mini_val`` become ``train`` / ``val``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mta_plugin._fileio import atomic_write_json
from mta_plugin.data._io import load_json
from mta_plugin.errors import DataFormatError

DEFAULT_SPLITS_FILE = "splits.json"

_DEVKIT_KEYS: dict[str, dict[str, str]] = {
    "v1.0-trainval": {"train": "train", "val": "val"},
    "v1.0-mini": {"train": "mini_train", "val": "mini_val"},
    "v1.0-test": {"test": "test"},
}
"""Our split name -> devkit split name, per nuScenes version."""


def check_splits(data: Any, where: str = "the splits") -> dict[str, list[str]]:
    """Check a decoded split mapping and return it as ``dict[str, list[str]]``.

    Raises:
        DataFormatError: If it is not an object of lists of unique scene-name strings.
    """
    if not isinstance(data, Mapping):
        raise DataFormatError(
            f'Expected {where} to be a JSON object like {{"train": [scene names], '
            f'"val": [...]}}, got {type(data).__name__}'
        )
    out: dict[str, list[str]] = {}
    for split, names in data.items():
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise DataFormatError(
                f"Expected split {split!r} in {where} to be a list of scene names (strings), "
                f"got {str(names)[:60]!r}"
            )
        if len(set(names)) != len(names):
            raise DataFormatError(f"Expected split {split!r} in {where} to have no duplicate names")
        out[str(split)] = list(names)
    return out


def read_splits(path: str | os.PathLike[str]) -> dict[str, list[str]]:
    """Read a split file.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "splits.json"
        >>> write_splits(p, {"train": ["scene-0001"], "val": ["scene-0002"]})
        >>> read_splits(p)["val"]
        ['scene-0002']
    """
    path = Path(path)
    return check_splits(load_json(path, what="splits file"), where=f"`{path}`")


def write_splits(path: str | os.PathLike[str], splits: Mapping[str, Sequence[str]]) -> None:
    """Write a split file atomically."""
    data = check_splits({k: list(v) for k, v in splits.items()}, where="`splits`")
    atomic_write_json(path, data, strict=True, indent=2)


def official_splits(version: str = "v1.0-trainval") -> dict[str, list[str]]:
    """The official nuScenes scene split of ``version``, taken from nuscenes-devkit.

    Raises:
        ModuleNotFoundError: If nuscenes-devkit is not installed.
        DataFormatError: If ``version`` is not a nuScenes version the devkit splits.
    """
    if version not in _DEVKIT_KEYS:
        raise DataFormatError(
            f"Expected `version` to be one of {sorted(_DEVKIT_KEYS)}, got {version!r}"
        )
    try:
        from nuscenes.utils.splits import create_splits_scenes
    except ImportError as err:
        raise ModuleNotFoundError(
            "Writing the official nuScenes splits needs nuscenes-devkit: "
            "`pip install nuscenes-devkit` (or write the splits JSON by hand)"
        ) from err
    scenes = create_splits_scenes()
    return {ours: list(scenes[theirs]) for ours, theirs in _DEVKIT_KEYS[version].items()}


def write_official_splits(path: str | os.PathLike[str], version: str = "v1.0-trainval") -> Path:
    """Write the official split of ``version`` (from nuscenes-devkit) as a split file."""
    write_splits(path, official_splits(version))
    return Path(path)
