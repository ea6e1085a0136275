"""Load and check the JSON tables of a nuScenes version folder (no nuscenes-devkit needed).

A version folder ``<root>/<version>/`` holds one JSON list per table. Only the fields this
package reads are checked (presence and type), so that files from newer devkit releases with
extra fields still load. Every problem raises :class:`~mta_plugin.errors.DataFormatError`
naming the file, the record (index and token) and the field at fault.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mta_plugin.data._io import load_json
from mta_plugin.errors import DataFormatError

TABLE_NAMES: tuple[str, ...] = (
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "instance",
    "category",
    "attribute",
    "visibility",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
)
"""The nuScenes tables the reader needs, each stored as ``<root>/<version>/<name>.json``."""


def _is_number(value: Any) -> bool:
    # Python's json module decodes the non-standard literals NaN and Infinity: refuse them here,
    # so a NaN box or pose is reported with its file and record instead of poisoning the losses.
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _is_vector(size: int) -> Callable[[Any], bool]:
    def check(value: Any) -> bool:
        return isinstance(value, list) and len(value) == size and all(map(_is_number, value))

    return check


def _is_intrinsic(value: Any) -> bool:
    # Cameras carry a 3x3 matrix, lidar and radar an empty list.
    return isinstance(value, list) and (
        len(value) == 0 or (len(value) == 3 and all(map(_is_vector(3), value)))
    )


def _is_str(value: Any) -> bool:
    return isinstance(value, str)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_str_list(value: Any) -> bool:
    return isinstance(value, list) and all(isinstance(v, str) for v in value)


_CHECKS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "str": (_is_str, "a string"),
    "int": (_is_int, "an integer"),
    "number": (_is_number, "a finite number"),
    "bool": (lambda v: isinstance(v, bool), "a boolean"),
    "vec3": (_is_vector(3), "a list of 3 numbers, all finite"),
    "quat": (_is_vector(4), "a list of 4 numbers, all finite (quaternion w, x, y, z)"),
    "str_list": (_is_str_list, "a list of strings"),
    "intrinsic": (_is_intrinsic, "a 3x3 list of finite numbers or an empty list"),
}

TABLE_FIELDS: dict[str, dict[str, str]] = {
    "scene": {
        "token": "str",
        "name": "str",
        "description": "str",
        "log_token": "str",
        "first_sample_token": "str",
    },
    "sample": {
        "token": "str",
        "timestamp": "number",
        "scene_token": "str",
        "next": "str",
        "prev": "str",
    },
    "sample_data": {
        "token": "str",
        "sample_token": "str",
        "ego_pose_token": "str",
        "calibrated_sensor_token": "str",
        "filename": "str",
        "width": "int",
        "height": "int",
        "timestamp": "number",
        "is_key_frame": "bool",
    },
    "sample_annotation": {
        "token": "str",
        "sample_token": "str",
        "instance_token": "str",
        "attribute_tokens": "str_list",
        "visibility_token": "str",
        "translation": "vec3",
        "size": "vec3",
        "rotation": "quat",
        "num_lidar_pts": "int",
        "num_radar_pts": "int",
        "next": "str",
        "prev": "str",
    },
    "instance": {"token": "str", "category_token": "str"},
    "category": {"token": "str", "name": "str"},
    "attribute": {"token": "str", "name": "str"},
    "visibility": {"token": "str", "level": "str"},
    "sensor": {"token": "str", "channel": "str", "modality": "str"},
    "calibrated_sensor": {
        "token": "str",
        "sensor_token": "str",
        "translation": "vec3",
        "rotation": "quat",
        "camera_intrinsic": "intrinsic",
    },
    "ego_pose": {"token": "str", "translation": "vec3", "rotation": "quat", "timestamp": "number"},
    "log": {"token": "str", "location": "str"},
}
"""Fields read from each table and their expected types (other fields are ignored)."""


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _record_label(record: dict[str, Any]) -> str:
    """``token '…'`` plus ``, sample '…'`` for records that belong to a sample (annotations, sample_data)."""
    label = f"token {_short(record.get('token'))}"
    if isinstance(record.get("sample_token"), str):
        label += f", sample {_short(record['sample_token'])}"
    return label


def check_table(name: str, records: Any, path: Path) -> list[dict[str, Any]]:
    """Check one decoded table against :data:`TABLE_FIELDS` and return it.

    Raises:
        DataFormatError: If ``records`` is not a list of objects, a record misses a field or
            holds a value of the wrong type, or two records share a token.
    """
    if not isinstance(records, list):
        raise DataFormatError(
            f"Expected nuScenes table `{path}` to be a JSON list of records, "
            f"got {type(records).__name__}"
        )
    fields = [(field, *_CHECKS[kind]) for field, kind in TABLE_FIELDS[name].items()]
    seen: set[str] = set()
    for index, record in enumerate(records):
        if not isinstance(record, dict):
            raise DataFormatError(
                f"Expected record {index} of `{path}` to be a JSON object, "
                f"got {type(record).__name__}: {_short(record)}"
            )
        for field, check, description in fields:
            if field not in record:
                raise DataFormatError(
                    f"Expected record {index} ({_record_label(record)}) of `{path}` "
                    f"to have the field `{field}`, got the fields {sorted(record)}"
                )
            if not check(record[field]):
                raise DataFormatError(
                    f"Expected `{field}` of record {index} ({_record_label(record)}) "
                    f"of `{path}` to be {description}, got {_short(record[field])}"
                )
        token = record["token"]
        if token in seen:
            raise DataFormatError(f"Expected unique tokens in `{path}`, got {token!r} twice")
        seen.add(token)
    return records


class NuScenesTables:
    """The checked tables of one nuScenes version folder, indexed by token.

    Args:
        root: The dataset root (holding ``samples/`` and the version folder).
        version: The version folder name, e.g. ``"v1.0-trainval"`` or ``"v1.0-mini"``.

    Raises:
        DataFormatError: If the version folder or a table is missing or malformed.

    Example:
        >>> tables = NuScenesTables("data/nuscenes", "v1.0-mini")  # doctest: +SKIP
        >>> tables.get("scene", tables["scene"][0]["token"])["name"]  # doctest: +SKIP
        'scene-0061'
    """

    def __init__(self, root: str | os.PathLike[str], version: str = "v1.0-trainval") -> None:
        self.root = Path(root)
        self.version = version
        folder = self.root / version
        if not folder.is_dir():
            raise DataFormatError(
                f"Expected the nuScenes version folder `{folder}` to exist, got no such folder "
                f"(check `data_root` and `version`)"
            )
        self.tables: dict[str, list[dict[str, Any]]] = {}
        self._index: dict[str, dict[str, dict[str, Any]]] = {}
        for name in TABLE_NAMES:
            path = self.path_of(name)
            records = check_table(name, load_json(path, what="nuScenes table"), path)
            self.tables[name] = records
            self._index[name] = {record["token"]: record for record in records}

    def path_of(self, table: str) -> Path:
        """The JSON file of ``table``."""
        return self.root / self.version / f"{table}.json"

    def __getitem__(self, table: str) -> list[dict[str, Any]]:
        return self.tables[table]

    def get(self, table: str, token: str, referrer: str = "") -> dict[str, Any]:
        """The record of ``table`` with ``token``.

        Args:
            table: Table name.
            token: The record's token.
            referrer: Where the token came from, for the error message
                (e.g. ``"`instance_token` of sample_annotation 'ab..'"``).

        Raises:
            DataFormatError: If no such record exists (a dangling foreign key).
        """
        try:
            return self._index[table][token]
        except KeyError:
            where = f" (referenced by {referrer})" if referrer else ""
            raise DataFormatError(
                f"Expected token {token!r} to exist in `{self.path_of(table)}`{where}, "
                f"got no such record"
            ) from None

    def has(self, table: str, token: str) -> bool:
        """Whether ``table`` holds a record with ``token``."""
        return token in self._index[table]
