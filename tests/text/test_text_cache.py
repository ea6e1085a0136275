"""CaptionEmbeddingCache in one process: counts, layout, corruption, identities, compaction."""

from __future__ import annotations

import json
import os
import pickle
import sys
import time

import pytest
import torch

from mta_plugin.errors import DataFormatError, MTAConfigError, MTAError, MTAWarning, ShapeError
from mta_plugin.text import CaptionEmbeddingCache, HashingTextEncoder, TextEncoder, caption_key
from mta_plugin.text import cache as cache_module


class CountingEncoder:
    """Wraps an encoder and records every batch it is asked to encode."""

    def __init__(self, inner):
        self.inner = inner
        self.identity = inner.identity
        self.dim = inner.dim
        self.batch_invariant = getattr(inner, "batch_invariant", False)  # a wrapper keeps the claim
        self.batches: list[list[str]] = []

    def encode(self, captions):
        self.batches.append(list(captions))
        return self.inner.encode(captions)

    @property
    def encoded(self) -> list[str]:
        return [caption for batch in self.batches for caption in batch]


class RefusingEncoder(CountingEncoder):
    def encode(self, captions):
        raise AssertionError(f"encoder called for {list(captions)}")


def _expected(encoder, captions):
    return torch.stack([encoder.vector(caption) for caption in captions])


def _files(cache, suffix):
    return sorted(p for p in (cache.directory / "shards").iterdir() if p.name.endswith(suffix))


@pytest.fixture
def hashing():
    return HashingTextEncoder(dim=8)


def test_each_unique_caption_is_encoded_once_across_calls_and_runs(tmp_path, hashing):
    counting = CountingEncoder(hashing)
    cache = CaptionEmbeddingCache(tmp_path, counting)
    first = ["a car", "a bus", "a car", "a cone"]
    second = ["a bus", "a truck", "a truck", "a car"]
    assert torch.equal(cache.get(first), _expected(hashing, first))
    assert torch.equal(cache.get(second), _expected(hashing, second))
    assert sorted(counting.encoded) == ["a bus", "a car", "a cone", "a truck"]
    assert cache.stats.as_dict() == {
        "lookups": 8, "hits": 4, "misses": 4, "encoded": 4,
        "shards_written": 2, "shards_loaded": 0, "corrupt_shards": 0,
    }

    rerun = CountingEncoder(hashing)
    again = CaptionEmbeddingCache(tmp_path, rerun)
    assert len(again) == 4 and "a truck" in again and "a tram" not in again
    both = first + second + ["a tram"]
    assert torch.equal(again.get(both), _expected(hashing, both))
    assert rerun.encoded == ["a tram"]
    assert again.stats.hits == 8 and again.stats.misses == 1 and again.stats.shards_loaded == 2


def test_misses_are_batched_and_split_into_shards(tmp_path, hashing):
    counting = CountingEncoder(hashing)
    cache = CaptionEmbeddingCache(tmp_path, counting, batch_size=2, max_shard_rows=3)
    captions = [f"object {i}" for i in range(5)]
    out = cache.get(captions)
    assert [len(batch) for batch in counting.batches] == [2, 1, 2]
    assert len(_files(cache, ".safetensors")) == 2
    out[0] = 0.0  # the result is a copy, not a view of the cache
    assert torch.equal(cache.get(captions[:1]), _expected(hashing, captions[:1]))


def test_layout_is_safetensors_plus_json_and_never_pickle(tmp_path, hashing):
    cache = CaptionEmbeddingCache(tmp_path, hashing)
    cache.get(["a car", "a bus"])
    namespace = json.loads((cache.directory / "namespace.json").read_text())
    assert namespace["identity"] == hashing.identity and namespace["dim"] == 8
    (index_path,) = _files(cache, ".json")
    index = json.loads(index_path.read_text())
    assert index["captions"] == ["a bus", "a car"]  # misses are stored in sorted order
    assert index["keys"] == [caption_key(hashing.identity, c) for c in ("a bus", "a car")]
    from safetensors.torch import load_file

    stored = load_file(str(index_path.with_suffix(".safetensors")))["embeddings"]
    assert torch.equal(stored, _expected(hashing, ["a bus", "a car"]))
    names = [p.name for p in tmp_path.rglob("*") if p.is_file()]
    assert not [n for n in names if n.endswith((".pt", ".pkl", ".pickle")) or n.startswith(".tmp")]


def test_truncated_shard_raises_naming_the_file(tmp_path, hashing):
    CaptionEmbeddingCache(tmp_path, hashing).get(["a car", "a bus"])
    cache = CaptionEmbeddingCache(tmp_path, RefusingEncoder(hashing))
    (shard,) = _files(cache, ".safetensors")
    shard.write_bytes(shard.read_bytes()[:50])
    with pytest.raises(DataFormatError, match=rf"{shard.name}.*50 bytes where its index records"):
        cache.get(["a car"])


def test_altered_shard_of_the_same_size_is_detected(tmp_path, hashing):
    CaptionEmbeddingCache(tmp_path, hashing).get(["a car", "a bus"])
    cache = CaptionEmbeddingCache(tmp_path, RefusingEncoder(hashing))
    (shard,) = _files(cache, ".safetensors")
    data = bytearray(shard.read_bytes())
    data[-1] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DataFormatError, match="SHA-256 differs"):
        cache.get(["a bus"])


def test_reencode_policy_sets_corrupt_shards_aside(tmp_path, hashing):
    CaptionEmbeddingCache(tmp_path, hashing, max_shard_rows=2).get(["a", "b", "c"])
    counting = CountingEncoder(hashing)
    cache = CaptionEmbeddingCache(tmp_path, counting, on_corrupt="reencode")
    broken = _files(cache, ".safetensors")[0]  # holds "a" and "b"
    broken.write_bytes(broken.read_bytes()[:-7])
    with pytest.warns(MTAWarning, match="corrupt"):
        out = cache.get(["c", "a", "b"])
    assert torch.equal(out, _expected(hashing, ["c", "a", "b"]))
    assert sorted(counting.encoded) == ["a", "b"]
    assert cache.stats.corrupt_shards == 1
    assert (broken.parent / (broken.name + ".corrupt")).exists()
    assert (broken.parent / (broken.stem + ".json.corrupt")).exists()
    healed = CaptionEmbeddingCache(tmp_path, RefusingEncoder(hashing))
    assert torch.equal(healed.get(["a", "b", "c"]), _expected(hashing, ["a", "b", "c"]))


def test_broken_or_orphaned_index_files(tmp_path, hashing):
    CaptionEmbeddingCache(tmp_path, hashing, max_shard_rows=1).get(["a", "b"])
    directory = CaptionEmbeddingCache(tmp_path, hashing).directory / "shards"
    first, second = sorted(directory.glob("*.json"))
    first.write_text(first.read_text()[:20])
    with pytest.raises(DataFormatError, match=rf"{first.name}.*unreadable index"):
        CaptionEmbeddingCache(tmp_path, hashing)
    second.with_suffix(".safetensors").unlink()
    with pytest.warns(MTAWarning):
        cache = CaptionEmbeddingCache(tmp_path, CountingEncoder(hashing), on_corrupt="reencode")
        assert torch.equal(cache.get(["a", "b"]), _expected(hashing, ["a", "b"]))
    assert cache.stats.corrupt_shards == 2 and cache.stats.encoded == 2


def test_each_identity_has_its_own_namespace(tmp_path, hashing):
    other = HashingTextEncoder(dim=8, seed=1)
    a = CaptionEmbeddingCache(tmp_path, hashing)
    b = CaptionEmbeddingCache(tmp_path, other)
    assert a.directory != b.directory
    assert torch.equal(a.get(["a car"]), _expected(hashing, ["a car"]))
    assert torch.equal(b.get(["a car"]), _expected(other, ["a car"]))
    assert b.stats.encoded == 1


def test_identity_mismatches_on_disk_are_errors(tmp_path, hashing):
    other = HashingTextEncoder(dim=8, seed=1)
    a = CaptionEmbeddingCache(tmp_path, hashing)
    a.get(["a car"])
    with pytest.raises(DataFormatError, match="itself a namespace folder"):
        CaptionEmbeddingCache(a.directory, other)
    b = CaptionEmbeddingCache(tmp_path, other)
    for path in _files(a, ""):
        (b.directory / "shards" / path.name).write_bytes(path.read_bytes())
    with pytest.raises(DataFormatError, match="copied from another namespace"):
        CaptionEmbeddingCache(tmp_path, other)
    meta_path = a.directory / "namespace.json"
    meta = json.loads(meta_path.read_text())
    meta["identity"] = "minilm-l6-v2:0123456789abcdef:l2:max256"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DataFormatError, match="belongs to another encoder"):
        CaptionEmbeddingCache(tmp_path, hashing)


def test_bad_encoder_output_is_rejected(tmp_path):
    class Liar:
        identity, dim = "liar:v1", 4

        def encode(self, captions):
            return torch.zeros(len(captions), 5)

    class NaNs(Liar):
        identity = "nans:v1"

        def encode(self, captions):
            return torch.full((len(captions), 4), float("nan"))

    with pytest.raises(ShapeError, match=r"return shape \[1, 4\], got \[1, 5\]"):
        CaptionEmbeddingCache(tmp_path, Liar()).get(["a"])
    with pytest.raises(MTAError, match="finite"):
        CaptionEmbeddingCache(tmp_path, NaNs()).get(["a"])
    assert not list(tmp_path.rglob("*.safetensors"))


def test_arguments_are_checked(tmp_path, hashing):
    with pytest.raises(MTAConfigError, match="TextEncoder protocol"):
        CaptionEmbeddingCache(tmp_path, object())
    with pytest.raises(MTAConfigError, match="`on_corrupt`"):
        CaptionEmbeddingCache(tmp_path, hashing, on_corrupt="ignore")
    with pytest.raises(MTAConfigError, match="`batch_size`"):
        CaptionEmbeddingCache(tmp_path, hashing, batch_size=0)
    with pytest.raises(MTAError, match="single str"):
        CaptionEmbeddingCache(tmp_path, hashing).get("a car")


def test_warm_fills_once_and_reports_progress(tmp_path, hashing, capsys):
    counting = CountingEncoder(hashing)
    cache = CaptionEmbeddingCache(tmp_path, counting, max_shard_rows=4)
    captions = [f"caption {i % 7}" for i in range(20)]
    assert cache.warm(captions, batch_size=3) == 7
    assert "Encoding captions" in capsys.readouterr().err
    assert [len(batch) for batch in counting.batches] == [3, 1, 3]
    assert cache.warm(captions) == 0
    assert torch.equal(cache.get(captions), _expected(hashing, captions))
    assert cache.stats.encoded == 7


def test_warm_without_tqdm_is_quiet(tmp_path, hashing, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tqdm", None)
    cache = CaptionEmbeddingCache(tmp_path, hashing)
    assert cache.warm(["a", "b"], progress=True) == 2
    assert capsys.readouterr().err == ""


def test_compact_merges_shards_and_removes_stale_files(tmp_path, hashing):
    cache = CaptionEmbeddingCache(tmp_path, hashing, max_shard_rows=2)
    captions = [f"c{i}" for i in range(5)]
    for caption in captions:
        cache.get([caption])
    shards = cache.directory / "shards"
    stale, fresh = shards / ".tmp-stale", shards / ".tmp-fresh"
    stale.write_bytes(b"x")
    fresh.write_bytes(b"x")
    old = time.time() - 2 * 3600
    os.utime(stale, (old, old))
    assert cache.compact() == 5
    assert len(_files(cache, ".safetensors")) == 3  # 5 rows, at most 2 per shard
    assert not stale.exists() and fresh.exists()
    reader = CaptionEmbeddingCache(tmp_path, RefusingEncoder(hashing))
    assert torch.equal(reader.get(captions), _expected(hashing, captions))
    assert cache.compact() == 3 and len(_files(cache, ".json")) == 3


def test_shards_written_or_compacted_by_another_object_are_found(tmp_path, hashing):
    reader = CaptionEmbeddingCache(tmp_path, RefusingEncoder(hashing))
    writer = CaptionEmbeddingCache(tmp_path, hashing, max_shard_rows=1)
    writer.get(["a", "b"])
    assert torch.equal(reader.get(["b"]), _expected(hashing, ["b"]))  # re-listed on the miss
    writer.get(["c"])
    late = CaptionEmbeddingCache(tmp_path, RefusingEncoder(hashing))  # indexes a, b, c
    writer.compact()  # replaces the shards `late` indexed but has not read
    assert torch.equal(late.get(["a", "c"]), _expected(hashing, ["a", "c"]))


def test_unwritable_directory_keeps_working_in_memory(tmp_path, hashing, monkeypatch):
    def refuse(path, data):
        raise PermissionError(f"read-only: {path}")

    monkeypatch.setattr(cache_module, "atomic_write_bytes", refuse)
    counting = CountingEncoder(hashing)
    cache = CaptionEmbeddingCache(tmp_path, counting)
    with pytest.warns(MTAWarning, match="in memory only"):
        assert torch.equal(cache.get(["a", "b"]), _expected(hashing, ["a", "b"]))
    assert torch.equal(cache.get(["b", "a"]), _expected(hashing, ["b", "a"]))
    assert counting.encoded == ["a", "b"] and cache.stats.shards_written == 0
    assert not list(tmp_path.rglob("*.safetensors"))


def test_cache_is_an_encoder_outside_module_trees_and_pickles(tmp_path, hashing):
    cache = CaptionEmbeddingCache(tmp_path, hashing)
    assert isinstance(cache, TextEncoder)
    assert cache.identity == hashing.identity and cache.dim == 8
    assert torch.equal(cache.encode(["a car"]), _expected(hashing, ["a car"]))
    holder = torch.nn.Linear(1, 1)
    holder.targets = cache
    assert set(holder.state_dict()) == {"weight", "bias"}
    copy = pickle.loads(pickle.dumps(cache))
    assert len(copy) == 1 and torch.equal(copy.get(["a car"]), _expected(hashing, ["a car"]))
    assert copy.stats.encoded == 0
    assert cache.get([]).shape == (0, 8)

