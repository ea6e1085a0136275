"""Filling the caption cache: chunked flushes, resume after SIGKILL, one canonical fill for every path.

Issue 10 item 5: ``mta-cache-text`` saved nothing when killed at 256 of 1,472 captions, and it
warmed in first-seen order over train+val while ``mta-train`` warmed in sorted order over train,
so a cache it filled gave other BLA targets (in the last bits) than a cold run.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import open_dict

from mta_plugin.cli.cache_text import run_cache_text
from mta_plugin.text import CaptionEmbeddingCache, HashingTextEncoder, TextTargets

HERE = Path(__file__).resolve().parent
SRC = HERE.parents[1] / "src"
DATA = ["data.generate_if_missing.num_scenes=3", "data.generate_if_missing.samples_per_scene=2",
        "data.image_size=[96,54]"]


class _Counting:
    def __init__(self, inner):
        self.inner, self.identity, self.dim = inner, inner.identity, inner.dim
        self.batch_invariant = getattr(inner, "batch_invariant", False)
        self.batches: list[list[str]] = []

    def encode(self, captions):
        self.batches.append(list(captions))
        return self.inner.encode(captions)


def _committed(root: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(root.glob("*/shards/*.json"))]


@pytest.fixture(scope="module")
def datamodule(tmp_path_factory):
    """The 3-scene synthetic dataset the configs below describe, generated through them."""
    from mta_plugin.cli._common import build_datamodule

    root = tmp_path_factory.mktemp("fill") / "data"
    dm = build_datamodule(_cfg(root, root.parent / "unused", []), "fit")
    dm.all_captions("train")  # generates the dataset if missing
    return dm


@pytest.fixture(scope="module")
def dataset(datamodule):
    return Path(datamodule.data_root)


def _cfg(data_root: Path, cache: Path, extra: list[str]):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("cache_text", overrides=DATA + [f"mta.text_cache_dir={cache}"] + extra)
    with open_dict(cfg):
        cfg.data.data_root = str(data_root)
        cfg.paths.output_dir = str(cache.parent / "cache_text_run")  # no Hydra runtime when composed in a test
    return cfg


def test_warm_flushes_one_shard_per_chunk_in_sorted_order(tmp_path):
    counting = _Counting(HashingTextEncoder(dim=8))
    cache = CaptionEmbeddingCache(tmp_path, counting, chunk_size=3)
    captions = [f"caption {i}" for i in (7, 3, 5, 0, 6, 1, 4, 2)]
    assert cache.warm(captions + captions[:2], progress=False) == 8
    shards = _committed(tmp_path)
    assert [s["captions"] for s in shards] == [
        ["caption 0", "caption 1", "caption 2"], ["caption 3", "caption 4", "caption 5"],
        ["caption 6", "caption 7"]]
    assert [len(b) for b in counting.batches] == [3, 3, 2]  # never more than a chunk in flight
    with pytest.raises(Exception, match="`chunk_size`"):
        CaptionEmbeddingCache(tmp_path, counting, chunk_size=0)


def test_a_killed_mta_cache_text_loses_at_most_one_chunk_and_a_rerun_continues(tmp_path, dataset, datamodule):
    chunk = 8
    cache = tmp_path / "cache"
    first_log, second_log = tmp_path / "killed.log", tmp_path / "rerun.log"
    encoder = ["~mta.text_encoder.kind", "+mta.text_encoder._target_=tests.text._text_helpers.SlowLoggingEncoder",
               f"chunk_size={chunk}", "progress=false"]
    every = set(datamodule.all_captions("train")) | set(datamodule.all_captions("val"))
    assert len(every) > chunk  # the premise: a second chunk exists, in flight when the process is killed
    # the encoder returns the first chunk, then holds the second (logged, never returned) until killed: no race
    command = [sys.executable, "-m", "mta_plugin.cli.cache_text", *DATA, f"data.data_root={dataset}",
               f"mta.text_cache_dir={cache}", *encoder, f"+mta.text_encoder.log={first_log}",
               f"+mta.text_encoder.hold_after={chunk}", f"hydra.run.dir={tmp_path / 'hydra'}"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), str(HERE.parents[1])]), "OMP_NUM_THREADS": "1"}
    child = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 240

    def logged() -> int:
        return len(first_log.read_text().splitlines()) if first_log.exists() else 0

    while logged() <= chunk and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert child.poll() is None, child.communicate()[0].decode()[-2000:]  # held in the second chunk: kill it
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=60)
    assert child.returncode == -signal.SIGKILL

    saved = [c for shard in _committed(cache) for c in shard["captions"]]
    encoded = first_log.read_text().splitlines()
    assert saved and len(saved) % chunk == 0
    assert len(encoded) - len(saved) <= chunk  # what the kill lost: at most the chunk in flight

    summary = run_cache_text(_cfg(dataset, cache, encoder + [f"+mta.text_encoder.log={second_log}"]))
    rerun = second_log.read_text().splitlines()
    assert summary["newly_encoded"] == len(rerun) == summary["unique"] - len(saved)
    assert not set(rerun) & set(saved) and set(rerun) | set(saved) == every
    assert len(saved) == chunk and len(encoded) == min(2 * chunk, len(every))  # the chunk in flight was lost
    assert saved == sorted(saved) and max(saved) < min(rerun)  # the fill continued where it stopped


def test_every_way_of_filling_the_cache_gives_bitwise_equal_minilm_targets(tmp_path, dataset, datamodule, minilm):
    """mta-cache-text (train+val), mta-train's warm-up (train, sorted), steps on a cold cache, no cache."""
    train = datamodule.all_captions("train")
    assert len(train) > 8

    run_cache_text(_cfg(dataset, tmp_path / "cli", ["progress=false"]))  # builds its own MiniLM
    from_cli = TextTargets(minilm, str(tmp_path / "cli"))
    by_cli = from_cli(train)
    assert from_cli._disk.stats.encoded == 0  # everything came from the CLI's shards

    warmed = TextTargets(minilm, str(tmp_path / "warm"))  # what MTACallback(warm_captions=...) calls
    assert warmed.warm(train, progress=False) == len(set(train))
    by_warm = warmed(train)

    steps = list(train)
    random.Random(0).shuffle(steps)
    batches = [steps[i : i + 4] for i in range(0, len(steps), 4)]
    for name, targets in (("cold", TextTargets(minilm, str(tmp_path / "cold"))), ("memory", TextTargets(minilm))):
        for batch in batches:  # encoded on the fly, a step's captions at a time
            targets(batch)
        assert torch.equal(targets(train), by_warm), name
    assert torch.equal(by_cli, by_warm)
    alone = torch.cat([minilm.encode([caption]) for caption in train])  # the definition of the rule
    assert torch.equal(by_warm, alone)


def _varied_captions(count: int, seed: int = 0) -> list[str]:
    """Captions of 3 to 30 words: lengths vary, so batching pads and a transformer's last bits move."""
    words = ("the a red blue car truck is parked moving slowly near ego vehicle left right ahead behind "
             "pedestrian crossing road").split()
    rng = random.Random(seed)
    return [" ".join(rng.choice(words) for _ in range(rng.randint(3, 30))) for _ in range(count)]


def test_fill_order_and_batching_do_not_change_a_single_bit(tmp_path, minilm):
    """The same captions through a superset fill in first-seen order (``mta-cache-text`` over train+val),
    a sorted warm-up of the subset (``mta-train`` / ``MTACallback``), cold steps, and no cache."""
    every = _varied_captions(64)
    train = every[::2]
    alone = torch.cat([minilm.encode([caption]) for caption in train])
    batched = minilm.encode(sorted(train))  # what the former sorted warm-up computed
    order = {caption: i for i, caption in enumerate(sorted(train))}
    assert not torch.equal(batched[[order[c] for c in train]], alone), (
        "batching no longer changes MiniLM's output here: this test would not tell the rule apart")

    superset = CaptionEmbeddingCache(tmp_path / "cli", minilm, chunk_size=16)
    superset.warm(list(dict.fromkeys(every)), progress=False)
    warmed = TextTargets(minilm, str(tmp_path / "warm"))
    warmed.warm(train, progress=False)
    results = {"cli": TextTargets(minilm, str(tmp_path / "cli"))(train), "warm": warmed(train)}
    for name, targets in (("cold", TextTargets(minilm, str(tmp_path / "cold"))), ("memory", TextTargets(minilm))):
        for start in range(0, len(train), 5):
            targets(train[start : start + 5])
        results[name] = targets(train)
    for name, got in results.items():
        assert torch.equal(got, alone), name


def test_batch_invariance_is_declared_and_not_inherited_through_an_encode_override():
    from mta_plugin.text import PrecomputedTextEmbeddings, encode_exact, is_batch_invariant

    class Shifted(HashingTextEncoder):
        def encode(self, captions):
            return super().encode(captions) + 1e-6 * len(captions)  # depends on the batch

    assert is_batch_invariant(HashingTextEncoder(dim=4))
    assert is_batch_invariant(PrecomputedTextEmbeddings(embeddings={"a": [1.0]}))
    assert not is_batch_invariant(Shifted(dim=4))
    sensitive, invariant = _Counting(Shifted(dim=4)), _Counting(HashingTextEncoder(dim=4))
    captions = [f"c{i}" for i in range(5)]
    alone = torch.cat([Shifted(dim=4).encode([c]) for c in captions])
    assert torch.equal(encode_exact(sensitive, captions), alone)
    assert [len(b) for b in sensitive.batches] == [1] * 5
    encode_exact(invariant, captions, batch_size=2)
    assert [len(b) for b in invariant.batches] == [2, 2, 1]
    assert encode_exact(invariant, []).shape == (0, 4)
