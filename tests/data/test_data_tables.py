"""Malformed nuScenes tables raise DataFormatError naming the file, record and field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mta_plugin.data import TABLE_NAMES, NuScenesReader, NuScenesTables
from mta_plugin.errors import DataFormatError, MTAError


def _path(root: Path, table: str) -> Path:
    return root / "v1.0-trainval" / f"{table}.json"


def _rewrite(root: Path, table: str, fn) -> Path:
    path = _path(root, table)
    path.write_text(json.dumps(fn(json.loads(path.read_text()))))
    return path


def test_all_tables_load(tiny_dataset) -> None:
    tables = NuScenesTables(tiny_dataset.root, "v1.0-trainval")
    assert set(tables.tables) == set(TABLE_NAMES)


@pytest.mark.parametrize("table", TABLE_NAMES)
def test_missing_table_names_the_file(tiny_copy: Path, table: str) -> None:
    path = _path(tiny_copy, table)
    path.unlink()
    with pytest.raises(DataFormatError, match="no such file") as info:
        NuScenesTables(tiny_copy, "v1.0-trainval")
    assert str(path) in str(info.value)


def test_missing_version_folder(tiny_dataset) -> None:
    with pytest.raises(DataFormatError, match="version folder"):
        NuScenesTables(tiny_dataset.root, "v1.0-mini")


def test_truncated_table(tiny_copy: Path) -> None:
    path = _path(tiny_copy, "sample_annotation")
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(DataFormatError, match="valid JSON") as info:
        NuScenesTables(tiny_copy, "v1.0-trainval")
    assert str(path) in str(info.value)
    assert isinstance(info.value, MTAError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("table", "edit", "match"),
    [
        ("scene", lambda rs: {"records": rs}, "JSON list of records, got dict"),
        ("sample", lambda rs: [*rs, "not-a-record"], r"record \d+ .*JSON object, got str"),
        (
            "sample_annotation",
            lambda rs: [{k: v for k, v in rs[0].items() if k != "size"}, *rs[1:]],
            "to have the field `size`",
        ),
        (
            "sample_annotation",
            lambda rs: [{**rs[0], "translation": [1.0, 2.0]}, *rs[1:]],
            "`translation` of record 0 .*list of 3 numbers",
        ),
        (
            "ego_pose",
            lambda rs: [{**rs[0], "rotation": "identity"}, *rs[1:]],
            "`rotation` of record 0 .*quaternion",
        ),
        (
            "sample_data",
            lambda rs: [{**rs[0], "is_key_frame": "yes"}, *rs[1:]],
            "`is_key_frame` .*a boolean",
        ),
        (
            "calibrated_sensor",
            lambda rs: [{**rs[0], "camera_intrinsic": [[1, 0], [0, 1]]}, *rs[1:]],
            "`camera_intrinsic`",
        ),
        (
            "sample_annotation",
            lambda rs: [{**rs[0], "num_lidar_pts": 3.5}, *rs[1:]],
            "`num_lidar_pts` .*an integer",
        ),
        ("instance", lambda rs: [*rs, rs[0]], "unique tokens"),
    ],
)
def test_wrong_types_name_file_and_field(tiny_copy: Path, table: str, edit, match: str) -> None:
    path = _rewrite(tiny_copy, table, edit)
    with pytest.raises(DataFormatError, match=match) as info:
        NuScenesTables(tiny_copy, "v1.0-trainval")
    assert str(path) in str(info.value)


def test_dangling_foreign_key_names_the_table_and_referrer(tiny_copy: Path) -> None:
    _rewrite(
        tiny_copy, "sample_annotation", lambda rs: [{**rs[0], "instance_token": "0" * 32}, *rs[1:]]
    )
    tables = NuScenesTables(tiny_copy, "v1.0-trainval")
    with pytest.raises(
        DataFormatError, match="'0{32}' to exist in .*instance.json.*sample_annotation"
    ):
        NuScenesReader(tables).read()


def test_camera_without_intrinsic_is_an_error(tiny_copy: Path) -> None:
    _rewrite(
        tiny_copy,
        "calibrated_sensor",
        lambda rs: [
            {**r, "camera_intrinsic": []} if r["sensor_token"] == rs[0]["sensor_token"] else r
            for r in rs
        ],
    )
    with pytest.raises(DataFormatError, match="3x3 matrix for camera CAM_FRONT"):
        NuScenesReader(NuScenesTables(tiny_copy, "v1.0-trainval")).read()


def test_cycle_in_sample_chain(tiny_copy: Path) -> None:
    scenes = json.loads(_path(tiny_copy, "scene").read_text())
    first = scenes[0]["first_sample_token"]
    _rewrite(
        tiny_copy,
        "sample",
        lambda rs: [
            {**r, "next": first} if r["token"] == scenes[0]["last_sample_token"] else r for r in rs
        ],
    )
    with pytest.raises(DataFormatError, match="cycle"):
        NuScenesReader(NuScenesTables(tiny_copy, "v1.0-trainval")).read()
