"""PrecomputedTextEmbeddings: files written with numpy / safetensors, read back by the class."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.text import (
    CaptionEmbeddingCache,
    MissingEmbeddingError,
    PrecomputedTextEmbeddings,
    TextEncoder,
)

CAPTIONS = ["a car", "a bus", "a cone", "a truck", "a barrier"]
MATRIX = torch.arange(15, dtype=torch.float32).reshape(5, 3) / 7.0


def _write_pair(folder, suffix=".safetensors", captions=CAPTIONS, matrix=MATRIX):
    path = folder / f"table{suffix}"
    if suffix == ".safetensors":
        save_file({"embeddings": matrix}, str(path))
    else:
        np.save(path, matrix.numpy())
    (folder / "captions.json").write_text(json.dumps(captions), encoding="utf-8")
    return path


@pytest.mark.parametrize("suffix", [".safetensors", ".npy"])
def test_files_are_looked_up_by_caption(tmp_path, suffix):
    table = PrecomputedTextEmbeddings(_write_pair(tmp_path, suffix))
    assert isinstance(table, TextEncoder)
    assert table.dim == 3 and len(table) == 5 and "a bus" in table
    out = table.encode(["a truck", "a car", "a truck"])
    assert out.dtype == torch.float32
    assert torch.equal(out, MATRIX[[3, 0, 3]])
    assert table.identity.startswith("precomputed:")


def test_identity_depends_on_content_not_on_source(tmp_path):
    from_file = PrecomputedTextEmbeddings(
        _write_pair(tmp_path, ".npy"), captions_path=tmp_path / "captions.json"
    )
    mapping = {caption: MATRIX[i].tolist() for i, caption in enumerate(CAPTIONS)}
    from_dict = PrecomputedTextEmbeddings(embeddings=dict(reversed(list(mapping.items()))))
    assert from_dict.identity == from_file.identity
    mapping["a cone"] = [0.0, 0.0, 1.0]
    assert PrecomputedTextEmbeddings(embeddings=mapping).identity != from_file.identity


def test_missing_captions_are_counted_and_named():
    table = PrecomputedTextEmbeddings(embeddings={"a car": [1.0, 0.0]})
    wanted = ["a car", "x1", "x2", "x1", "x3", "x4"]
    with pytest.raises(MissingEmbeddingError, match=r"got 4 missing: 'x1', 'x2', 'x3' and 1 more"):
        table.encode(wanted)
    assert issubclass(MissingEmbeddingError, DataFormatError)


def test_duplicate_captions_must_agree(tmp_path):
    same = PrecomputedTextEmbeddings(
        _write_pair(tmp_path, matrix=MATRIX[[0, 1, 0]], captions=["a", "b", "a"])
    )
    assert len(same) == 2
    with pytest.raises(DataFormatError, match="rows 0 and 2 differing for caption 'a'"):
        PrecomputedTextEmbeddings(
            _write_pair(tmp_path, matrix=MATRIX[:3], captions=["a", "b", "a"])
        )


def test_malformed_inputs_name_the_file(tmp_path):
    with pytest.raises(DataFormatError, match="one caption per embedding row"):
        PrecomputedTextEmbeddings(_write_pair(tmp_path, captions=CAPTIONS[:4]))
    with pytest.raises(DataFormatError, match="existing file"):
        PrecomputedTextEmbeddings(tmp_path / "nothing.npy")
    (tmp_path / "table.txt").write_text("1 2 3")
    with pytest.raises(DataFormatError, match=r"\.safetensors or \.npy"):
        PrecomputedTextEmbeddings(tmp_path / "table.txt")
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DataFormatError, match="objects.npy"):
        PrecomputedTextEmbeddings(tmp_path / "objects.npy")
    two = tmp_path / "two.safetensors"
    save_file({"a": MATRIX, "b": MATRIX.clone()}, str(two))
    with pytest.raises(DataFormatError, match="'embeddings'"):
        PrecomputedTextEmbeddings(two)
    bad = MATRIX.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        PrecomputedTextEmbeddings(_write_pair(tmp_path, matrix=bad))
    (tmp_path / "captions.json").write_text('{"a car": 0}')
    save_file({"embeddings": MATRIX[:1]}, str(tmp_path / "one.safetensors"))
    with pytest.raises(DataFormatError, match="JSON list of caption strings"):
        PrecomputedTextEmbeddings(tmp_path / "one.safetensors")


def test_source_arguments_are_checked():
    with pytest.raises(MTAConfigError, match="neither"):
        PrecomputedTextEmbeddings()
    with pytest.raises(MTAConfigError, match="both"):
        PrecomputedTextEmbeddings("x.npy", embeddings={"a": [1.0]})
    with pytest.raises(MTAConfigError, match="empty mapping"):
        PrecomputedTextEmbeddings(embeddings={})
    with pytest.raises(DataFormatError, match="1-D of shape"):
        PrecomputedTextEmbeddings(embeddings={"a": [1.0, 2.0], "b": [1.0]})


def test_works_behind_the_cache(tmp_path):
    table = PrecomputedTextEmbeddings(_write_pair(tmp_path))
    cache = CaptionEmbeddingCache(tmp_path / "cache", table)
    assert torch.equal(cache.get(["a bus", "a cone"]), MATRIX[[1, 2]])
    with pytest.raises(MissingEmbeddingError):
        cache.get(["a tram"])
