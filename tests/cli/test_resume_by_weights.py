"""``mta-train ckpt_path=...`` resumed after an interruption ends with the weights of the uninterrupted run, bitwise.

Three tiny runs of the real command (in-process ``run_train``; the reference stack, its shuffled datamodule,
AdamW with the cosine schedule, MTA with BLA + DCA): ``straight`` trains 2 epochs of 3 steps; ``interrupted`` is
the same run stopped by an exception right after step 4, its last checkpoint the one written after step 3 (the
end of epoch 1); ``resumed`` continues from that checkpoint to the end. Every tensor of the resumed run's state
(stack, MTA heads, optimizer moments) must equal the straight run's, the counters too. A fourth run resumed from
the same checkpoint without its random streams shows what they are needed for: the stack's own draws (the
loader's shuffle, the caption subsets) then differ and so do the weights.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import open_dict

from mta_plugin.cli.train import run_train
from tests.cli._killer import Interrupted

TINY = [
    "data.generate_if_missing.num_scenes=5",
    "data.generate_if_missing.samples_per_scene=2",
    "data.image_size=[96,54]",
    "trainer.max_epochs=2",
    "trainer.limit_train_batches=3",
    "trainer.enable_progress_bar=false",
    "evaluate.after_fit=false",
    "export.enabled=false",
    "mta.text_encoder.kind=hashing",
    "+mta.text_encoder.dim=32",
    "torch_threads=1",  # one thread: bitwise runs, and no spinning threads on a busy machine
    "callbacks.model_checkpoint.every_n_epochs=null",
    "+callbacks.model_checkpoint.every_n_train_steps=3",
]


def _run(tmp_path: Path, name: str, extra: list[str]) -> dict | None:
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("train", overrides=TINY + extra)
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / name)
        cfg.data.data_root = str(tmp_path / "data")
        cfg.mta.text_cache_dir = str(tmp_path / "cache")
    return run_train(cfg)


def _last(tmp_path: Path, name: str) -> dict:
    return torch.load(tmp_path / name / "checkpoints" / "last.ckpt", weights_only=True)


def _differ(a: dict, b: dict) -> list[str]:
    assert list(a) == list(b)
    return [k for k in a if not torch.equal(a[k], b[k])]


def _moments(ckpt: dict) -> dict[str, torch.Tensor]:
    state = ckpt["optimizer_states"][0]["state"]
    return {f"{i}.{k}": v for i, s in state.items() for k, v in s.items() if isinstance(v, torch.Tensor)}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("resume_by_weights")
    threads = torch.get_num_threads()  # run_train applies torch_threads to the whole process: put it back after
    try:
        _interrupt_and_resume(tmp)
    finally:
        torch.set_num_threads(threads)
    return tmp


def _interrupt_and_resume(tmp: Path) -> None:
    assert _run(tmp, "straight", [])["global_step"] == 6
    with pytest.raises(Interrupted):
        _run(tmp, "interrupted", ["+callbacks.stop._target_=tests.cli._killer.RaiseAtStep", "+callbacks.stop.step=4"])
    middle = tmp / "interrupted" / "checkpoints" / "last.ckpt"
    assert torch.load(middle, weights_only=True)["global_step"] == 3
    assert _run(tmp, "resumed", [f"ckpt_path={middle}"])["global_step"] == 6
    without = torch.load(middle, weights_only=True)
    without["callbacks"] = {k: v for k, v in without["callbacks"].items() if k != "RandomState"}
    torch.save(without, tmp / "without_random_state.ckpt")
    _run(tmp, "resumed_without", [f"ckpt_path={tmp / 'without_random_state.ckpt'}"])


def test_the_interrupted_runs_checkpoint_is_the_straight_runs_at_that_step(runs):
    middle = torch.load(runs / "interrupted" / "checkpoints" / "last.ckpt", weights_only=True)
    twin = next((runs / "straight" / "checkpoints").glob("*step=3.ckpt"))
    assert not _differ(middle["state_dict"], torch.load(twin, weights_only=True)["state_dict"])
    assert set(middle["callbacks"]["RandomState"]) >= {"torch", "numpy", "python"}


def test_resumed_run_equals_the_uninterrupted_run_tensor_by_tensor(runs):
    straight, resumed = _last(runs, "straight"), _last(runs, "resumed")
    assert resumed["global_step"] == straight["global_step"] == 6
    s, r = straight["state_dict"], resumed["state_dict"]
    assert any(k.startswith("mta.bla.") for k in s) and any(k.startswith("mta.dca.") for k in s)
    differ = _differ(s, r)
    assert not differ, f"{len(differ)} of {len(s)} tensors differ, e.g. {differ[:3]}"
    assert not _differ(_moments(straight), _moments(resumed))  # AdamW's moments and step counts too
    mta = lambda ckpt: next(v for k, v in ckpt["callbacks"].items() if "MTACallback" in k)["stats"]  # noqa: E731
    assert mta(resumed) == mta(straight) and mta(straight)["steps"] == 6
    # not trivial: the steps after the resume point moved the stack and the heads
    middle = torch.load(runs / "interrupted" / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    moved = _differ(middle, s)
    assert any(k.startswith("stack.") for k in moved) and any(k.startswith("mta.") for k in moved)


def test_without_its_random_streams_the_resumed_run_goes_elsewhere(runs):
    """Why the checkpoint holds the random streams: the reference stack's shuffle and caption subsets draw."""
    assert _differ(_last(runs, "straight")["state_dict"], _last(runs, "resumed_without")["state_dict"])
