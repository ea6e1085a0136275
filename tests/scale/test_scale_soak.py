"""Soak: 2,000 small training steps with the taps active leak neither memory, hooks nor captured tensors.

The toy stack trains through a Lightning ``Trainer`` with the MTA callback (hashing text encoder, one
CPU thread). What is checked, after a warm-up of :data:`WARMUP_STEPS` steps and at the end:

* process RSS grows by less than :data:`RSS_TOLERANCE`. Why 5 MB: over the measured steps RSS moved by
  well under 2 MB on our CPU (allocator and Lightning's epoch bookkeeping settling), while keeping only the
  captured tensors of every step alive would add at least ``steps * capture_bytes`` (about 15 MB here,
  and far more for a retained autograd graph); the test asserts that margin instead of assuming it;
* the number of live Python objects tracked by the garbage collector is flat (a leak of one object per
  step would add 1,500);
* the model carries exactly one forward hook per configured tap, at every check, and none after
  ``remove``;
* no captured tensor survives its step: at every ``on_train_batch_end`` (after the MTA callback disarms)
  every tap slot is empty and every weak reference to a tensor captured during that step is dead.
"""

from __future__ import annotations

import ctypes
import gc
import time
import weakref
from typing import Any

import lightning.pytorch as pl
import pytest
import torch

from mta_plugin import MTACallback
from mta_plugin.core import get_mta
from tests.scale._scale_helpers import (
    ToyLit,
    ToyScenes,
    collate_toy,
    forward_hook_count,
    rss_bytes,
    toy_losses,
    toy_mta_config,
)

pytestmark = pytest.mark.slow

STEPS = 2000
WARMUP_STEPS = 500
RSS_TOLERANCE = 5 * 2**20
GC_OBJECT_TOLERANCE = 200


class SoakLit(ToyLit):
    """ToyLit's step without its per-step history (a test convenience); keeps weak references to the captures."""

    def __init__(self) -> None:
        super().__init__(lr=0.01)
        self.captured: list[weakref.ref] = []
        self.capture_bytes = 0

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        base, _, _ = toy_losses(self.stack, batch)
        taps = list(get_mta(self).taps)  # read before MTA.compute, which releases the captures once read
        self.captured = [weakref.ref(t.value) for t in taps]  # raises if a slot is empty (tap did not fire)
        self.capture_bytes = sum(t.value.untyped_storage().nbytes() for t in taps)
        mta = self.mta_loss(captions=batch["captions"], query_index=batch["query_index"],
                            caption_mask=batch["caption_mask"], valid=batch["valid"], batch_size=len(batch["x"]))
        return base + mta


class Watch(pl.Callback):
    """Listed after the MTA callback: checks slots and weak references once the step is over."""

    def __init__(self) -> None:
        self.checked_steps = 0
        self.live_after_step: list[int] = []
        self.filled_slots_after_step = 0
        self.snapshots: dict[str, dict[str, int]] = {}

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        taps = list(get_mta(pl_module).taps)
        self.filled_slots_after_step += sum(t.value is not None or t.fired > 0 for t in taps)
        live = sum(ref() is not None for ref in pl_module.captured)
        if live:
            self.live_after_step.append(trainer.global_step)
        self.checked_steps += 1
        if trainer.global_step in (WARMUP_STEPS, STEPS):
            self.snapshots["warmup" if trainer.global_step == WARMUP_STEPS else "end"] = snapshot(pl_module)


def release_free_memory() -> None:
    """Collect cyclic garbage and hand free heap pages back to the OS, so RSS counts live memory only.

    Lightning makes some reference cycles every step; the collector frees them, but glibc keeps the pages
    until ``malloc_trim``. Without it, RSS at a check depends on when the last automatic collection ran.
    """
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: RSS is measured as it is
        pass


def snapshot(model: torch.nn.Module) -> dict[str, int]:
    release_free_memory()
    return {"rss": rss_bytes(), "gc_objects": len(gc.get_objects()), "hooks": forward_hook_count(model),
            "time_ns": time.perf_counter_ns()}


@pytest.fixture
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_soak_no_growth_in_memory_hooks_or_captured_tensors(one_thread, capsys) -> None:
    cfg = toy_mta_config(text_encoder={"kind": "hashing", "dim": 16})
    model, watch = SoakLit(), Watch()
    hooks_before = forward_hook_count(model)
    # 32 samples, batch 4: every caption is seen (and memoised by the text targets) in the first epoch.
    loader = torch.utils.data.DataLoader(ToyScenes(32, seed=3), batch_size=4, collate_fn=collate_toy)
    trainer = pl.Trainer(max_steps=STEPS, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False,
                         callbacks=[MTACallback(cfg), watch])
    start = time.perf_counter()
    trainer.fit(model, loader)
    wall = time.perf_counter() - start
    mta = get_mta(model)
    expected_hooks = hooks_before + len(mta.taps.taps)  # one hook per configured tap (bla + 3 DCA)
    warm, end = watch.snapshots["warmup"], watch.snapshots["end"]
    measured = STEPS - WARMUP_STEPS
    with capsys.disabled():
        print(f"\nsoak: {trainer.global_step} steps in {wall:.1f} s; RSS after {WARMUP_STEPS} warm-up steps "
              f"{warm['rss'] / 2**20:.2f} MiB, at step {STEPS} {end['rss'] / 2**20:.2f} MiB "
              f"(growth {(end['rss'] - warm['rss']) / 2**20:+.2f} MiB); gc objects {warm['gc_objects']} -> "
              f"{end['gc_objects']}; forward hooks before fit {hooks_before}, warm-up {warm['hooks']}, "
              f"end {end['hooks']}; captured bytes per step {model.capture_bytes}")

    assert trainer.global_step == STEPS and watch.checked_steps == STEPS
    assert mta.stats["steps"] == STEPS
    # The tolerance would catch a leak of every step's captures (asserted, not assumed).
    assert measured * model.capture_bytes > 2 * RSS_TOLERANCE
    assert end["rss"] - warm["rss"] < RSS_TOLERANCE
    assert end["gc_objects"] - warm["gc_objects"] < GC_OBJECT_TOLERANCE
    assert hooks_before == 0 and warm["hooks"] == end["hooks"] == expected_hooks == 4
    assert watch.filled_slots_after_step == 0
    assert watch.live_after_step == []
    mta.remove()
    assert forward_hook_count(model) == 0
