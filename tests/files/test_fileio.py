"""mta_plugin._fileio: atomic writes, fsync, umask-honouring modes, and the plain-Python converter."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import stat
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from mta_plugin import _fileio
from mta_plugin._fileio import (
    atomic_open,
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    commit_file,
    current_umask,
    make_staging_dir,
    staging_dir,
    to_plain,
)
from mta_plugin.errors import MTAConfigError, MTAError

UMASKS = [0o022, 0o002]


@pytest.fixture(params=UMASKS, ids=lambda m: f"umask{m:03o}")
def umask(request):
    """Run the test under a given umask (restored afterwards)."""
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_current_umask_reads_without_changing_it(umask):
    assert current_umask() == umask
    assert current_umask() == umask  # unchanged by the read


def test_every_writer_gives_the_mode_a_plain_open_would(tmp_path, umask):
    expected = 0o666 & ~umask
    reference = tmp_path / "plain.txt"
    reference.write_text("x")  # what `open()` does under this umask: the independent reference
    assert _mode(reference) == expected
    atomic_write_bytes(tmp_path / "a.bin", b"a")
    atomic_write_json(tmp_path / "b.json", {"b": 1})
    with atomic_open(tmp_path / "c.pt", "wb") as handle:
        torch.save({"c": torch.ones(2)}, handle)
    with atomic_path(tmp_path / "sub" / "d.bin") as tmp:
        tmp.write_bytes(b"d")
    for name in ("a.bin", "b.json", "c.pt", "sub/d.bin"):
        assert _mode(tmp_path / name) == expected, name
    assert _mode(tmp_path / "sub") == 0o777 & ~umask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.json", "c.pt", "plain.txt", "sub"]


def test_staging_folders_are_not_private(tmp_path, umask):
    folder = make_staging_dir(tmp_path, "dataset")
    assert folder.name.startswith(_fileio.TEMP_PREFIX) and _mode(folder) == 0o777 & ~umask
    with staging_dir(tmp_path, "tok") as staged:
        (staged / "vocab.json").write_text("{}")
        commit_file(staged / "vocab.json", tmp_path / "vocab.json")
    assert not staged.exists()
    assert _mode(tmp_path / "vocab.json") == 0o666 & ~umask


def test_content_round_trips(tmp_path):
    atomic_write_json(tmp_path / "j.json", {"b": [1, 2], "a": "é"}, indent=1, sort_keys=True)
    assert (tmp_path / "j.json").read_text() == '{\n "a": "\\u00e9",\n "b": [\n  1,\n  2\n ]\n}'
    with atomic_open(tmp_path / "t.txt") as handle:
        handle.write("héllo")
    assert (tmp_path / "t.txt").read_bytes() == "héllo".encode()
    with pytest.raises(ValueError, match="`mode`"):
        with atomic_open(tmp_path / "x", "a"):
            pass


def test_json_is_strict_nan_is_null_or_refused_with_its_key_path(tmp_path):
    value = {"metrics": {"mAP": float("nan"), "NDS": 0.5}, "t": torch.tensor([1.0, float("inf")]),
             "where": tmp_path, "pair": (1, 2)}
    atomic_write_json(tmp_path / "loose.json", value, indent=2, sort_keys=True, newline=True)
    text = (tmp_path / "loose.json").read_text()
    assert text.endswith("}\n") and "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"metrics": {"mAP": None, "NDS": 0.5}, "t": [1.0, None], "where": str(tmp_path),
                                "pair": [1, 2]}
    (tmp_path / "strict.json").write_bytes(b"old")
    with pytest.raises(MTAError, match=r"got nan at strict.json\['metrics'\]\['mAP'\]"):
        atomic_write_json(tmp_path / "strict.json", value, strict=True)
    with pytest.raises(MTAError, match=r"got inf at strict.json\['t'\]\[1\]"):
        atomic_write_json(tmp_path / "strict.json", {"t": torch.tensor([1.0, float("inf")])}, strict=True)
    assert (tmp_path / "strict.json").read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loose.json", "strict.json"]


def test_finite_json_is_what_json_dumps_writes(tmp_path):
    value = {"b": [1, 2.5, None, True], "a": {"é": "x", "1": [[]]}}
    for options in ({}, {"indent": 1, "sort_keys": True, "ensure_ascii": False}, {"indent": 2, "strict": True}):
        atomic_write_json(tmp_path / "j.json", value, **options)
        dumps = {k: v for k, v in options.items() if k != "strict"}
        assert (tmp_path / "j.json").read_text(encoding="utf-8") == json.dumps(value, **dumps)


class _Unpicklable:
    def __reduce__(self):
        raise pickle.PicklingError("cannot pickle this on purpose")


@pytest.mark.parametrize("failure", ["writer", "replace", "interrupt", "json"])
def test_a_failure_mid_write_keeps_the_old_file_and_leaves_no_temp_file(tmp_path, monkeypatch, failure):
    target = tmp_path / "results.json"
    target.write_bytes(b"old")
    if failure == "writer":  # torch.save fails after writing part of the file
        with pytest.raises(pickle.PicklingError):
            with atomic_open(target, "wb") as handle:
                torch.save({"ok": torch.ones(1000), "bad": _Unpicklable()}, handle)
    elif failure == "replace":
        def refuse(src, dst):
            raise OSError("disk full")

        monkeypatch.setattr(_fileio.os, "replace", refuse)
        with pytest.raises(OSError, match="disk full"):
            atomic_write_bytes(target, b"new")
    elif failure == "interrupt":
        with pytest.raises(KeyboardInterrupt):
            with atomic_open(target, "w") as handle:
                handle.write("half")
                raise KeyboardInterrupt
    else:
        with pytest.raises(TypeError):
            atomic_write_json(target, {"not json": object()})
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_a_writer_that_writes_nothing_is_an_error(tmp_path):
    with pytest.raises(MTAConfigError, match="to write a file"):
        with atomic_path(tmp_path / "model.onnx"):
            pass
    assert list(tmp_path.iterdir()) == []


def test_file_and_folder_are_fsynced_before_and_after_the_rename(tmp_path, monkeypatch):
    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append("fsync-dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync-file")
        real_fsync(fd)

    def replace(src, dst):
        events.append("replace")
        real_replace(src, dst)

    monkeypatch.setattr(_fileio.os, "fsync", fsync)
    monkeypatch.setattr(_fileio.os, "replace", replace)
    atomic_write_bytes(tmp_path / "a", b"a")
    expected = ["fsync-file", "replace"] + (["fsync-dir"] if sys.platform != "win32" else [])
    assert events == expected


@dataclasses.dataclass
class _Node:
    size: tuple = (1, 2)
    where: Path = Path("/data")


def test_to_plain_converts_omegaconf_dataclasses_and_paths():
    cfg = OmegaConf.create({"root": "/x", "dir": "${root}/cache", "sizes": [1, 2], "nested": {"a": None}})
    plain = to_plain(cfg)
    assert plain == {"root": "/x", "dir": "/x/cache", "sizes": [1, 2], "nested": {"a": None}}
    assert type(plain) is dict and type(plain["sizes"]) is list
    assert to_plain({"node": _Node(), 3: (Path("a"),)}) == {"node": {"size": [1, 2], "where": "/data"},
                                                           "3": ["a"]}
    assert to_plain(OmegaConf.create([1, {"b": 2}])) == [1, {"b": 2}]
    marker = object()
    assert to_plain({"x": marker})["x"] is marker  # kept as is unless strict
    with pytest.raises(MTAConfigError, match="Expected `build config` to hold plain values.*object"):
        to_plain({"x": marker}, strict=True, what="build config")


def test_module_examples_run():
    import doctest

    assert doctest.testmod(_fileio, raise_on_error=True).attempted >= 5
