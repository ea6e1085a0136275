"""Split files and the nuscenes-devkit helper (with a stand-in devkit module)."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import pytest

from mta_plugin.data import official_splits, read_splits, write_official_splits, write_splits
from mta_plugin.errors import DataFormatError


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "splits.json"
    write_splits(path, {"train": ["scene-0001", "scene-0002"], "val": ("scene-0003",)})
    assert read_splits(path) == {"train": ["scene-0001", "scene-0002"], "val": ["scene-0003"]}
    assert [p.name for p in tmp_path.iterdir()] == ["splits.json"]  # no temp file left


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ('["scene-0001"]', "JSON object like"),
        ('{"train": "scene-0001"}', "split 'train' .*list of scene names"),
        ('{"train": [1, 2]}', "split 'train' .*list of scene names"),
        ('{"train": ["a", "a"]}', "no duplicate"),
        ('{"train": ["a"', "valid JSON"),
    ],
)
def test_malformed_split_files(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "splits.json"
    path.write_text(content)
    with pytest.raises(DataFormatError, match=match) as info:
        read_splits(path)
    assert str(path) in str(info.value)


@pytest.fixture
def fake_devkit(monkeypatch: pytest.MonkeyPatch) -> None:
    scenes = {
        "train": ["scene-0001"],
        "val": ["scene-0003"],
        "test": ["scene-0077"],
        "mini_train": ["scene-0061"],
        "mini_val": ["scene-0103"],
    }
    module = types.ModuleType("nuscenes.utils.splits")
    module.create_splits_scenes = lambda verbose=False: scenes  # type: ignore[attr-defined]
    for name, mod in (
        ("nuscenes", types.ModuleType("nuscenes")),
        ("nuscenes.utils", types.ModuleType("nuscenes.utils")),
        ("nuscenes.utils.splits", module),
    ):
        monkeypatch.setitem(sys.modules, name, mod)


def test_official_splits_from_devkit(fake_devkit, tmp_path: Path) -> None:
    assert official_splits("v1.0-trainval") == {"train": ["scene-0001"], "val": ["scene-0003"]}
    assert official_splits("v1.0-mini") == {"train": ["scene-0061"], "val": ["scene-0103"]}
    assert official_splits("v1.0-test") == {"test": ["scene-0077"]}
    path = write_official_splits(tmp_path / "splits.json", "v1.0-mini")
    assert read_splits(path)["val"] == ["scene-0103"]
    with pytest.raises(DataFormatError, match="`version` to be one of"):
        official_splits("v2.0")


def test_official_splits_without_devkit(monkeypatch: pytest.MonkeyPatch) -> None:
    # None makes `import` fail, also when an earlier test has imported the real devkit
    for name in ("nuscenes", "nuscenes.utils", "nuscenes.utils.splits"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ModuleNotFoundError, match="pip install nuscenes-devkit"):
        official_splits("v1.0-trainval")
