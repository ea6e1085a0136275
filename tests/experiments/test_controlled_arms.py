"""Attaching MTA changes nothing but the loss: with λ1 = λ2 = 0 the stack trains bitwise as the baseline.

The arms of a comparison must see the same batches, start from the same weights and get the same reductions.
Three ways attaching MTA could change them: drawing from the global torch stream (probe inputs, heads'
initialisation) moves the ``RandomSampler``'s order and the caption subsampling; a probe forward moves BatchNorm
statistics; Lightning's gradient clipping takes one norm over the stack and the heads. Each test here fails if
any of these happens.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import open_dict

from mta_plugin.cli.train import run_train

TINY = [
    "data.generate_if_missing.num_scenes=5",
    "data.generate_if_missing.samples_per_scene=2",
    "data.image_size=[96,54]",
    "trainer.max_epochs=2",
    "trainer.limit_train_batches=3",
    "evaluate.after_fit=false",
    "export.enabled=false",
    "mta.text_encoder.kind=hashing",
    "+mta.text_encoder.dim=32",
]


def _train(tmp_path: Path, name: str, overrides: list[str]) -> dict[str, torch.Tensor]:
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("train", overrides=TINY + overrides)
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / name)
        cfg.data.data_root = str(tmp_path / "data")
        cfg.mta.text_cache_dir = str(tmp_path / "cache")
    results = run_train(cfg)
    assert results["global_step"] == 6
    state = torch.load(Path(results["output_dir"]) / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    return state


@pytest.mark.slow
def test_mta_with_zero_weights_trains_the_stack_bitwise_as_the_baseline(tmp_path):
    baseline = _train(tmp_path, "baseline", ["experiment=baseline"])
    zero = _train(tmp_path, "zero", ["experiment=demo", "mta.bla.weight=0", "mta.dca.weight=0"])
    assert not any(k.startswith("mta.") for k in baseline)
    assert any(k.startswith("mta.") for k in zero)
    stack = [k for k in baseline if k.startswith("stack.")]
    assert stack and sorted(stack) == sorted(k for k in zero if k.startswith("stack."))
    differ = [k for k in stack if not torch.equal(baseline[k], zero[k])]
    assert not differ, f"{len(differ)} of {len(stack)} stack tensors differ, e.g. {differ[:3]}"
    # and the comparison can fail: MTA with its real weights moves the stack
    mta = _train(tmp_path, "mta", ["experiment=demo"])
    assert any(not torch.equal(baseline[k], mta[k]) for k in stack)
