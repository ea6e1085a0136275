"""`mta-train ckpt_path=...` continues a run killed with SIGKILL: step, optimizer, scheduler, MTA state."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.cli.test_train_cli import TINY

HERE = Path(__file__).resolve().parent


def _train(tmp_path: Path, run: str, extra: list[str]) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "mta_plugin.cli.train", *TINY, f"data.data_root={tmp_path / 'data'}",
           f"mta.text_cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={tmp_path / run}", "trainer.max_epochs=100",
           "trainer.max_steps=5", "callbacks.model_checkpoint.every_n_epochs=null",
           "+callbacks.model_checkpoint.every_n_train_steps=2", "evaluate.after_fit=false", "export.enabled=false",
           "trainer.enable_progress_bar=false", *extra]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE.parents[1]), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)


@pytest.mark.slow
def test_a_sigkilled_run_resumes_with_its_state(tmp_path):
    killed = _train(tmp_path, "killed",
                    ["+callbacks.kill._target_=tests.cli._killer.KillAtStep", "+callbacks.kill.step=3"])
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    run1 = tmp_path / "killed"
    assert json.loads((run1 / "status.json").read_text())["status"] == "running"  # never marked completed
    assert not (run1 / "results.json").exists()
    last = run1 / "checkpoints" / "last.ckpt"
    saved = torch.load(last, weights_only=True)
    assert saved["global_step"] == 2

    resumed = _train(tmp_path, "resumed", [f"ckpt_path={last}"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    run2 = tmp_path / "resumed"
    results = json.loads((run2 / "results.json").read_text())
    assert results["global_step"] == 5 and results["resumed_from"] == str(last)
    assert results["mta"]["stats"]["steps"] == 5  # 2 restored from the checkpoint + 3 after the resume
    # the resumed run's checkpoint every 2 steps: at global step 4, i.e. after 2 steps of its own
    final = torch.load(run2 / "checkpoints" / "last.ckpt", weights_only=True)
    assert final["global_step"] == 4
    # AdamW's per-parameter step counter: 4 only if the killed run's optimizer state was restored (2 if not)
    steps = {float(s["step"]) for s in final["optimizer_states"][0]["state"].values()}
    assert steps == {4.0}
    assert final["lr_schedulers"][0]["last_epoch"] == 4
    handle = lambda ckpt: next(v for k, v in ckpt["callbacks"].items() if "MTACallback" in k)  # noqa: E731
    assert handle(final)["text"] == handle(saved)["text"] and handle(saved)["text"]["cache_dir"] == str(
        tmp_path / "cache")
    assert json.loads((run2 / "status.json").read_text())["status"] == "completed"
