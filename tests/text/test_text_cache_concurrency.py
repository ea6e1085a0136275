"""Several processes (like DDP ranks) writing and reading one cache directory at once."""

from __future__ import annotations

import json
import multiprocessing
import random
import time
import traceback

import torch

from mta_plugin.text import CaptionEmbeddingCache, HashingTextEncoder

CAPTIONS = [f"object {i} is a {kind}" for i in range(18) for kind in ("car", "bus")]
WRITERS = 2


def _writer(root, rank, barrier, results):
    try:
        encoder = HashingTextEncoder(dim=16)
        cache = CaptionEmbeddingCache(root, encoder, batch_size=2)
        order = random.Random(rank).sample(CAPTIONS, len(CAPTIONS))
        barrier.wait(timeout=120)
        for start in range(0, len(order), 3):
            chunk = order[start : start + 3] + order[:1]
            out = cache.get(chunk)
            expected = torch.stack([encoder.vector(c) for c in chunk])
            if not torch.equal(out, expected):
                raise AssertionError(f"rank {rank}: wrong rows for {chunk}")
        results.put(("writer", rank, cache.stats.as_dict()))
    except BaseException:
        results.put(("error", rank, traceback.format_exc()))


class _Refusing(HashingTextEncoder):
    def encode(self, captions):
        raise AssertionError("the reader must never encode")


def _reader(root, barrier, results):
    try:
        encoder = _Refusing(dim=16)
        barrier.wait(timeout=120)
        checked, deadline = 0, time.monotonic() + 60
        while time.monotonic() < deadline:
            cache = CaptionEmbeddingCache(root, encoder)  # on_corrupt="raise": any torn read fails
            present = [c for c in CAPTIONS if c in cache]
            if present:
                expected = torch.stack([encoder.vector(c) for c in present])
                if not torch.equal(cache.get(present), expected):
                    raise AssertionError("reader saw wrong rows")
            checked += 1
            if len(present) == len(CAPTIONS):
                break
        results.put(("reader", 0, checked))
    except BaseException:
        results.put(("error", -1, traceback.format_exc()))


def test_concurrent_writers_and_a_reader_leave_a_consistent_cache(tmp_path):
    context = multiprocessing.get_context("spawn")
    barrier = context.Barrier(WRITERS + 1)
    results = context.Queue()
    processes = [
        context.Process(target=_writer, args=(str(tmp_path), rank, barrier, results))
        for rank in range(WRITERS)
    ]
    processes.append(context.Process(target=_reader, args=(str(tmp_path), barrier, results)))
    for process in processes:
        process.start()
    reports = [results.get(timeout=180) for _ in processes]
    for process in processes:
        process.join(timeout=60)
    errors = [report[2] for report in reports if report[0] == "error"]
    assert not errors, "\n".join(errors)
    assert all(process.exitcode == 0 for process in processes)

    writer_stats = [report[2] for report in reports if report[0] == "writer"]
    # Each rank encodes each caption at most once; together at least once.
    assert all(stats["encoded"] <= len(CAPTIONS) for stats in writer_stats)
    assert sum(stats["encoded"] for stats in writer_stats) >= len(CAPTIONS)

    encoder = HashingTextEncoder(dim=16)
    final = CaptionEmbeddingCache(tmp_path, _Refusing(dim=16))
    assert len(final) == len(CAPTIONS)
    expected = torch.stack([encoder.vector(c) for c in CAPTIONS])
    assert torch.equal(final.get(CAPTIONS), expected)
    shards = final.directory / "shards"
    assert not [p for p in shards.iterdir() if p.name.startswith(".")]
    for index in shards.glob("*.json"):
        meta = json.loads(index.read_text())
        assert (shards / f"{index.stem}.safetensors").stat().st_size == meta["bytes"]
