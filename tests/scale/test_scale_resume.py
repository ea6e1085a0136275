"""Kill a run mid-epoch, resume it from its last checkpoint, and get the uninterrupted run back exactly.

Three processes of ``_scale_resume_job.py`` (the toy stack with BLA + DCA, AdamW, two epochs of 8 steps):

* ``straight`` — uninterrupted;
* ``killed`` — checkpoints every 3 steps and SIGKILLs itself right after step 5 (mid-epoch, two steps past
  its last checkpoint, so the resumed run re-does steps 4 and 5);
* ``resume`` — ``Trainer.fit(ckpt_path=<step 3 checkpoint>)`` to the end of the two epochs.

The resumed run must equal the straight run **bitwise** (``torch.equal``), not within a tolerance: both are
single-threaded CPU runs of the same ops in the same order, and everything a resume restores (weights, AdamW
moments, the loader position, MTA's counters) is saved losslessly. Any state the checkpoint missed — a head, the
prompts, the CLIP temperature, an optimizer moment, a counter, the data position — shows up as a difference.
The killed and resumed runs share one caption-embedding cache, so captions the killed run encoded must not be
encoded again after the resume.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from mta_plugin import MTACallback
from mta_plugin.errors import MTAWarning
from mta_plugin.text import HashingTextEncoder
from tests.scale._scale_helpers import ResumableLoader, ToyLit, ToyScenes, toy_mta_config

pytestmark = pytest.mark.slow

JOB = Path(__file__).with_name("_scale_resume_job.py")
KILL_AFTER_STEP, CHECKPOINT_STEP, TOTAL_STEPS = 5, 3, 16


def _start(out: Path, mode: str, ckpt: Path | None = None) -> subprocess.Popen:
    args = [sys.executable, str(JOB), str(out), mode] + ([str(ckpt)] if ckpt else [])
    log = open(out / f"{mode}.log", "w")  # noqa: SIM115 - closed with the process below
    return subprocess.Popen(args, cwd=JOB.parent, stdout=log, stderr=subprocess.STDOUT)


def _finish(proc: subprocess.Popen, out: Path, mode: str) -> int:
    rc = proc.wait(timeout=300)
    proc.stdout and proc.stdout.close()
    if rc not in (0, -signal.SIGKILL):
        pytest.fail(f"{mode} run failed (rc={rc}):\n{(out / f'{mode}.log').read_text()[-3000:]}")
    return rc


def _losses(out: Path, mode: str) -> dict[int, dict]:
    lines = (out / mode / "losses.jsonl").read_text().splitlines()
    return {rec["global_step"]: rec for rec in map(json.loads, lines)}


def _encoded(out: Path, mode: str) -> list[str]:
    path = out / mode / "encoded.txt"
    return path.read_text().split("\n")[:-1] if path.exists() else []


def _captions_of_step(global_step: int) -> set[str]:
    """The captions of the batch trained at ``global_step`` (1-based), rebuilt like the job builds its loader."""
    loader = ResumableLoader(ToyScenes(16, seed=1, empty=[5]), batch_size=2, seed=3)
    for epoch in range(2):
        for index, batch in enumerate(loader):
            if epoch * len(loader) + index + 1 == global_step:
                return set(batch["captions"])
    raise AssertionError(global_step)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("resume")
    straight, killed = _start(out, "straight"), _start(out, "killed")  # independent: run side by side
    _finish(straight, out, "straight")
    assert _finish(killed, out, "killed") == -signal.SIGKILL, "the killed run was expected to die by SIGKILL"
    _finish(_start(out, "resume", out / "killed" / "ckpt" / f"step={CHECKPOINT_STEP}.ckpt"), out, "resume")
    return out


def test_killed_run_died_mid_epoch_after_a_checkpoint(runs: Path) -> None:
    assert not (runs / "killed" / "final.pt").exists()
    assert sorted(_losses(runs, "killed")) == list(range(1, KILL_AFTER_STEP + 1))
    assert sorted(p.name for p in (runs / "killed" / "ckpt").iterdir()) == [f"step={CHECKPOINT_STEP}.ckpt"]
    ckpt = torch.load(runs / "killed" / "ckpt" / f"step={CHECKPOINT_STEP}.ckpt", weights_only=False)
    assert ckpt["global_step"] == CHECKPOINT_STEP and ckpt["epoch"] == 0  # mid-epoch (8 steps per epoch)
    # MTA's counters are in the checkpoint, and agree with what the straight run did in its first 3 steps
    straight = _losses(runs, "straight")
    empty = sum(straight[s]["mta"] == 0.0 for s in range(1, CHECKPOINT_STEP + 1))
    assert empty >= 1  # the toy data has an empty step among the first three: the counter is exercised
    stats = ckpt["callbacks"]["MTACallback"]["stats"]  # every counter, in one dict
    assert set(stats) == {"steps", "skipped_nonfinite", "empty_steps", "dca_empty_rows", "dca_skipped_steps",
                          "excluded_captions"}
    assert {k: stats[k] for k in ("steps", "skipped_nonfinite", "empty_steps")} == {
        "steps": CHECKPOINT_STEP, "skipped_nonfinite": 0, "empty_steps": empty}
    # ... and so is the text cache handle: which encoder made the BLA targets, and where they are cached
    assert ckpt["callbacks"]["MTACallback"]["text"] == {"identity": HashingTextEncoder(dim=12).identity, "dim": 12,
                                                        "cache_dir": str(runs / "text_cache")}


def test_resumed_parameters_equal_uninterrupted_run_bitwise(runs: Path) -> None:
    straight = torch.load(runs / "straight" / "final.pt", weights_only=False)
    resumed = torch.load(runs / "resume" / "final.pt", weights_only=False)
    assert resumed["global_step"] == straight["global_step"] == TOTAL_STEPS
    assert resumed["loader"] == straight["loader"]
    s, r = straight["state_dict"], resumed["state_dict"]
    assert list(r) == list(s)
    for key in ("mta.bla.proj.0.weight", "mta.dca.prompts.prompts", "mta.dca.clip.logit_scale",
                "stack.caption_head.visual_blocks.0.lin.weight"):
        assert key in s, key
    diffs = {k: (r[k].double() - s[k].double()).abs().max().item() for k in s}
    assert all(torch.equal(r[k], s[k]) for k in s), {k: d for k, d in diffs.items() if d}
    # the equality is not trivial: every head tensor (prompts and temperature included) moved after the checkpoint
    ckpt = torch.load(runs / "killed" / "ckpt" / f"step={CHECKPOINT_STEP}.ckpt", weights_only=False)["state_dict"]
    assert [k for k in s if k.startswith("mta.") and torch.equal(ckpt[k], s[k])] == []


def test_resumed_losses_and_mta_counters_equal_uninterrupted_run(runs: Path) -> None:
    straight, killed, resumed = (_losses(runs, m) for m in ("straight", "killed", "resume"))
    assert sorted(straight) == list(range(1, TOTAL_STEPS + 1))
    assert sorted(resumed) == list(range(CHECKPOINT_STEP + 1, TOTAL_STEPS + 1))
    for step, rec in resumed.items():
        assert (rec["base"], rec["mta"], rec["epoch"]) == (straight[step]["base"], straight[step]["mta"],
                                                           straight[step]["epoch"]), step
    for step, rec in killed.items():
        assert (rec["base"], rec["mta"]) == (straight[step]["base"], straight[step]["mta"]), step
    s_stats = torch.load(runs / "straight" / "final.pt", weights_only=False)["stats"]
    r_stats = torch.load(runs / "resume" / "final.pt", weights_only=False)["stats"]
    assert r_stats == s_stats
    assert s_stats["steps"] == TOTAL_STEPS and s_stats["empty_steps"] == sum(v["mta"] == 0.0 for v in straight.values())


def test_captions_in_the_shared_cache_are_not_encoded_again_after_resume(runs: Path) -> None:
    straight, killed, resumed = (_encoded(runs, m) for m in ("straight", "killed", "resume"))
    assert len(set(straight)) == len(straight)  # each caption encoded once per run
    assert killed and resumed
    assert set(killed) & set(resumed) == set()
    assert sorted(killed + resumed) == sorted(straight)
    # the resumed run re-did steps 4 and 5, whose captions the killed run had put in the shared cache
    redone = _captions_of_step(CHECKPOINT_STEP + 1) | _captions_of_step(CHECKPOINT_STEP + 2)
    assert redone and redone <= set(killed)


def test_resuming_with_another_text_encoder_warns() -> None:
    def setup(encoder: HashingTextEncoder) -> MTACallback:
        callback = MTACallback(toy_mta_config(), text_encoder=encoder)
        callback.setup(None, ToyLit(), "fit")  # type: ignore[arg-type]  # setup does not use the trainer
        return callback

    saved = setup(HashingTextEncoder(dim=12)).state_dict()
    assert saved["text"]["identity"] == "hashing:dim12:seed0:l2"
    with warnings.catch_warnings():
        warnings.simplefilter("error", MTAWarning)
        setup(HashingTextEncoder(dim=12)).load_state_dict(saved)  # the same encoder: silent
    with pytest.warns(MTAWarning, match=r"another BLA text encoder.*identity.*hashing:dim12:seed0:l2.*seed1"):
        setup(HashingTextEncoder(dim=12, seed=1)).load_state_dict(saved)
