"""Two-process DDP (gloo, CPU) of the reference stack with MTA, in one spawn.

What one run checks:

* the heads are synced: each rank seeds its own (different) head initialisation, yet after DDP
  wrapping and after training both ranks hold identical head parameters, which moved from their
  initial values;
* the DCA contrastive loss gathers negatives across ranks (``dca.gather_distributed: true``) on
  steps where one rank has captioned objects and the other none, and on a step where neither has
  any, without a hang or a DDP unused-parameter error (``find_unused_parameters=False``);
* the validation metrics computed on each rank (torchmetrics sync) equal a single-process
  evaluation of the same data with the same weights.
"""

from __future__ import annotations

import json
import math
from datetime import timedelta
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.strategies import DDPStrategy

from mta_plugin import MTACallback
from mta_plugin.data import collate_caption_batch
from mta_plugin.reference import build_word_tokenizer
from mta_plugin.reference.evaluation import evaluate_module
from mta_plugin.reference.lit import ReferenceLitModule
from tests.scale._scale_helpers import REFERENCE_TINY, RankSlice, ReferenceScenes, reference_mta_config

pytestmark = pytest.mark.slow

# RankSlice gives rank r the samples r, r + 2, ...; batch size 1, so step k
# pairs sample 2k (rank 0) with 2k + 1 (rank 1): objects (2, 0) -> rank 1 has none; (3, 1); (0, 0) ->
# no captioned object anywhere; (1, 2).
TRAIN_OBJECTS = (2, 0, 3, 1, 0, 0, 1, 2)
VAL_OBJECTS = (2, 1, 3, 2)


class SeedPerRank(pl.Callback):
    """Seeds each rank differently before MTA builds its heads (listed before the MTA callback)."""

    def setup(self, trainer, pl_module, stage):
        torch.manual_seed(1000 + trainer.global_rank)


class DumpPerRank(pl.Callback):
    """Writes head parameters after DDP wrapping and at validation, and exact validation metrics."""

    def __init__(self, out: str) -> None:
        self.out = out

    def _save(self, trainer, pl_module, name: str) -> None:
        state = {k: v.detach().clone() for k, v in pl_module.state_dict().items()}
        torch.save(state, Path(self.out) / f"{name}-rank{trainer.global_rank}.pt")

    def on_fit_start(self, trainer, pl_module):
        self._save(trainer, pl_module, "start")

    def on_validation_epoch_end(self, trainer, pl_module):  # runs before the module's own epoch end
        values = {}
        for metric in pl_module._val_metrics.values():
            values.update({k: float(v) for k, v in metric.compute().items()})
        (Path(self.out) / f"metrics-rank{trainer.global_rank}.json").write_text(json.dumps(values))
        self._save(trainer, pl_module, "val")
        (Path(self.out) / f"stats-rank{trainer.global_rank}.json").write_text(
            json.dumps(pl_module.mta_controller.state_dict()))


def _module(tokenizer: str) -> ReferenceLitModule:
    torch.manual_seed(0)
    return ReferenceLitModule(stack=REFERENCE_TINY, tokenizer=tokenizer, optimizer={"scheduler": "none", "lr": 1e-3})


def test_ddp_heads_synced_negatives_gathered_metrics_equal_one_process(tmp_path):
    train, val = ReferenceScenes(TRAIN_OBJECTS, seed=1), ReferenceScenes(VAL_OBJECTS, seed=2)
    tokenizer = tmp_path / "tokenizer"
    build_word_tokenizer(train.captions() + val.captions(), save_dir=tokenizer)
    model = _module(str(tokenizer))
    loader = lambda ds: torch.utils.data.DataLoader(  # noqa: E731
        ds, batch_size=1, sampler=RankSlice(len(ds)), collate_fn=collate_caption_batch)
    trainer = pl.Trainer(
        accelerator="cpu", devices=2, max_epochs=1, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0, use_distributed_sampler=False,
        strategy=DDPStrategy(start_method="spawn", find_unused_parameters=False, timeout=timedelta(seconds=60)),
        callbacks=[SeedPerRank(), MTACallback(reference_mta_config(gather_distributed=True)),
                   DumpPerRank(str(tmp_path))],
    )
    trainer.fit(model, loader(train), loader(val))

    start = [torch.load(tmp_path / f"start-rank{r}.pt", weights_only=True) for r in range(2)]
    end = [torch.load(tmp_path / f"val-rank{r}.pt", weights_only=True) for r in range(2)]
    head_keys = [k for k in end[0] if k.startswith("mta.")]
    assert any(k.startswith("mta.bla.") for k in head_keys) and any(k.startswith("mta.dca.") for k in head_keys)
    for key in head_keys:
        assert torch.equal(start[0][key], start[1][key]), f"{key} not broadcast at wrapping"
        assert torch.equal(end[0][key], end[1][key]), f"{key} differs between ranks after training"
    moved = [k for k in head_keys if not torch.equal(start[0][k], end[0][k])]
    assert "mta.dca.prompts.prompts" in moved and "mta.dca.clip.logit_scale" in moved
    assert len(moved) == len(head_keys)
    for key in end[0]:  # the whole model, not only the heads
        assert torch.equal(end[0][key], end[1][key]), key
    stats = [json.loads((tmp_path / f"stats-rank{r}.json").read_text()) for r in range(2)]
    assert [s["steps"] for s in stats] == [4, 4]
    assert [s["empty_steps"] for s in stats] == [1, 2]  # rank 1 had none at steps 0 and 2, rank 0 at step 2

    # single-process evaluation of the same validation data with the weights the ranks validated with
    bare = _module(str(tokenizer))
    bare.load_state_dict({k: v for k, v in end[0].items() if not k.startswith("mta.")}, strict=True)
    expected = evaluate_module(bare, loader(val), keep_samples=0, progress=False).metrics
    assert expected["CIDEr@0.25"] >= 0 and not math.isnan(expected["NDS"])
    for rank in range(2):
        got = json.loads((tmp_path / f"metrics-rank{rank}.json").read_text())
        assert set(got) == set(expected)
        for key, value in expected.items():
            if math.isnan(value):
                assert math.isnan(got[key]), (rank, key)
            elif key in ("GT-NLL", "GT-PPL"):
                # teacher-forced float32 logits of other batches (a rank's batches are not the single process's):
                # the last float32 bits differ (measured: 1.1e-8 relative on a loaded 2-core machine)
                assert got[key] == pytest.approx(value, rel=1e-6), (rank, key)
            else:
                assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), (rank, key)
