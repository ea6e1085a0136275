"""A re-run of a multirun skips the runs that completed and redoes the rest (`mta_plugin.cli._resume`).

Most tests drive `_resume_app.py`, a Hydra app that runs through `run_resumable` exactly as `mta-train` does
but trains nothing (a sweep in about a second); one slow test does the same with two tiny `mta-train` runs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mta_plugin.cli._resume import config_differences, is_set_aside, previous_results
from tests.cli.test_train_cli import TINY

HERE = Path(__file__).resolve().parent


def _sweep(sweep: Path, *overrides: str, seeds: str = "0,1", fail_seed: str = "") -> subprocess.CompletedProcess:
    """Run the sweep; its ``.stdout`` holds stdout and stderr together (Hydra logs to stdout)."""
    cmd = [sys.executable, str(HERE / "_resume_app.py"), "-m", f"seed={seeds}", f"hydra.sweep.dir={sweep}",
           *overrides]
    env = {**os.environ, "RESUME_APP_FAIL_SEED": fail_seed}
    return subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=120,
                          cwd=sweep.parent, env=env)


def _results(folder: Path) -> dict:
    return json.loads((folder / "results.json").read_text())


def _status(folder: Path) -> str:
    return json.loads((folder / "status.json").read_text())["status"]


def _stamps(folder: Path) -> dict[str, int]:
    """mtime (ns) of every file the command wrote (Hydra's own .hydra/ and job .log are rewritten by Hydra)."""
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")
            if p.is_file() and ".hydra" not in p.parts and p.suffix != ".log"}


def _interrupt(folder: Path) -> None:
    """What a killed run leaves: status.json still `running` (from a process now gone) and no results.json."""
    status = json.loads((folder / "status.json").read_text())
    (folder / "status.json").write_text(json.dumps({**status, "status": "running", "pid": 2**22 + 1,
                                                    "host": os.uname().nodename}))
    (folder / "results.json").unlink()


def test_an_interrupted_sweep_resumes_skipping_what_finished(tmp_path):
    sweep = tmp_path / "sweep"
    assert _sweep(sweep).returncode == 0
    first, second = sweep / "seed=0", sweep / "seed=1"
    pid = _results(first)["pid"]
    _interrupt(second)
    (second / "checkpoints").mkdir()
    (second / "checkpoints" / "last.ckpt").write_text("half a run")
    before = _stamps(first)

    again = _sweep(sweep)
    assert again.returncode == 0, again.stdout
    assert "skipping" in again.stdout and str(first) in again.stdout
    assert _stamps(first) == before and _results(first)["pid"] == pid  # untouched, not recomputed
    assert _results(second)["pid"] != pid and _status(second) == "completed"  # redone
    assert not (second / "checkpoints").exists()  # from scratch, in a fresh folder
    aside = [p for p in sweep.iterdir() if p.name.startswith("seed=1.interrupted-")]
    assert len(aside) == 1 and is_set_aside(aside[0])
    assert (aside[0] / "checkpoints" / "last.ckpt").read_text() == "half a run"  # moved, never deleted
    assert _status(aside[0]) == "running" and not (aside[0] / "results.json").exists()
    assert (second / ".hydra" / "overrides.yaml").read_text() == (first / ".hydra" / "overrides.yaml").read_text(
        ).replace("seed=0", "seed=1")
    assert "running seed 1" in (second / "_resume_app.log").read_text()  # the job log is the new run's
    assert "moved the unfinished run folder" in again.stdout


def test_a_failed_run_is_moved_aside_and_redone(tmp_path):
    sweep = tmp_path / "sweep"
    failed = _sweep(sweep, fail_seed="1")
    assert failed.returncode == 1 and "fails on purpose" in failed.stdout
    assert _status(sweep / "seed=1") == "failed" and (sweep / "seed=1" / "FAILED").is_file()
    again = _sweep(sweep)
    assert again.returncode == 0, again.stdout
    assert _status(sweep / "seed=1") == "completed" and not (sweep / "seed=1" / "FAILED").exists()
    assert [p.name.split("-")[0] for p in sweep.iterdir() if is_set_aside(p)] == ["seed=1.failed"]


def test_a_completed_run_with_another_config_is_an_error_naming_the_key(tmp_path):
    sweep = tmp_path / "sweep"
    assert _sweep(sweep).returncode == 0
    before = _stamps(sweep / "seed=0")
    changed = _sweep(sweep, "value=2")
    assert changed.returncode == 1
    assert "1 differing key(s): `value`: 1 → 2" in changed.stdout
    assert all(text in changed.stdout for text in ("HINT:", "skip_completed=false", "hydra.sweep.dir"))
    assert _stamps(sweep / "seed=0") == before and _status(sweep / "seed=0") == "completed"  # not marked failed
    assert not any(is_set_aside(p) for p in sweep.iterdir())


def test_skip_completed_false_redoes_every_run(tmp_path):
    sweep = tmp_path / "sweep"
    assert _sweep(sweep).returncode == 0
    pid = _results(sweep / "seed=0")["pid"]
    again = _sweep(sweep, "skip_completed=false", "value=3")
    assert again.returncode == 0, again.stdout
    assert _results(sweep / "seed=0")["pid"] != pid and _results(sweep / "seed=0")["value"] == 3
    assert sorted(p.name.split("-")[0] for p in sweep.iterdir() if is_set_aside(p)) == [
        "seed=0.replaced", "seed=1.replaced"]
    bad = _sweep(sweep, "skip_completed=sometimes")
    assert bad.returncode == 1 and "Expected `skip_completed` to be bool" in bad.stdout


def test_a_run_still_running_in_a_live_process_is_refused(tmp_path):
    sweep = tmp_path / "sweep"
    assert _sweep(sweep, seeds="0").returncode == 0
    folder = sweep / "seed=0"
    (folder / "results.json").unlink()
    (folder / "status.json").write_text(json.dumps({"status": "running", "pid": os.getpid(),  # this test: alive
                                                    "host": os.uname().nodename}))
    again = _sweep(sweep, seeds="0")
    assert again.returncode == 1 and f"process {os.getpid()}" in again.stdout and "alive" in again.stdout
    assert _status(folder) == "running" and not any(is_set_aside(p) for p in sweep.iterdir())


def test_a_new_sweep_folder_is_not_moved_aside(tmp_path):
    sweep = tmp_path / "sweep"
    result = _sweep(sweep, seeds="0")
    assert result.returncode == 0 and "moved" not in result.stdout
    assert [p.name for p in sweep.iterdir() if p.is_dir()] == ["seed=0"]


def test_outside_a_multirun_nothing_is_skipped(tmp_path):
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"skip_completed": True, "paths": {"output_dir": str(tmp_path)}})
    (tmp_path / "status.json").write_text(json.dumps({"status": "completed"}))
    (tmp_path / "results.json").write_text("{}")
    assert previous_results(cfg, "mta-train") is None  # no Hydra multirun: a single run is never skipped


def test_config_differences_leave_out_the_run_folder_and_the_stage_paths():
    stored = {"seed": 0, "paths": {"output_dir": "/old/place/seed=0", "log_dir": "outputs"},
              "model": {"init_from": "/cache/det/last.ckpt", "init_from_modules": ["det"], "stack": {"llm_path": "x"}},
              "stages": {"detector": {"steps": 800}, "used": {"detector": "/cache/det"}}}
    current = {"seed": 0, "paths": {"output_dir": "/new/place/seed=0", "log_dir": "outputs"}, "skip_completed": True,
               "model": {"init_from": None, "init_from_modules": None, "stack": {"llm_path": None}},
               "stages": {"detector": {"steps": 800}}}
    # the detector stage set init_from*, not llm_path: that one is a real difference
    assert config_differences(stored, current) == ["`model.stack.llm_path`: 'x' → None"]
    current["stages"]["detector"]["steps"] = 400
    current["extra"] = 1
    assert config_differences(stored, current)[:2] == ["`extra`: <absent> → 1", "`model.stack.llm_path`: 'x' → None"]
    assert "`stages.detector.steps`: 800 → 400" in config_differences(stored, current)


def test_mta_compare_ignores_and_counts_folders_set_aside(tmp_path):
    from mta_plugin.cli.compare import compare

    sweep = tmp_path / "sweep"
    runs = (("mta=disabled,seed=0", "disabled", 0, 0.1), ("mta=default,seed=0", "default", 0, 0.3),
            ("mta=disabled,seed=1", "disabled", 1, 0.2), ("mta=default,seed=1", "default", 1, 0.3),
            ("mta=default,seed=1.interrupted-20250101T120000Z", "default", 1, 9.0))
    for name, arm, seed, value in runs:
        (sweep / name / ".hydra").mkdir(parents=True)
        (sweep / name / "results.json").write_text(json.dumps(
            {"mta": {"enabled": arm != "disabled"}, "overrides": [f"mta={arm}", f"seed={seed}"],
             "metrics": {"mAP": value}}))
    result = compare(sweep, metrics=["mAP"])  # the aside copy of seed 1 would be a second run of one seed
    row = next(r for r in result["rows"] if r["arm"] == "mta=default")
    assert row["n"] == 2 and row["diff_mean"] == pytest.approx(0.15) and len(result["ignored"]) == 1
    assert "1 run folder(s) moved aside by a resumed sweep ignored: mta=default,seed=1.interrupted-" in (
        sweep / "summary.md").read_text()


@pytest.mark.slow
def test_a_real_mta_train_sweep_resumes(tmp_path):
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "mta_plugin.cli.train", "-m", "experiment=compare", "mta=disabled", "seed=0,1",
           f"hydra.sweep.dir={sweep}", f"data.data_root={tmp_path / 'data'}", f"mta.text_cache_dir={tmp_path / 'c'}",
           *TINY, "trainer.limit_train_batches=2", "evaluate.bev_samples=0", "export.enabled=false",
           "evaluate.gt_box_captions=false"]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    done, cut = sweep / "mta=disabled,seed=0", sweep / "mta=disabled,seed=1"
    before = _stamps(done)
    assert "checkpoints/last.ckpt" in before
    _interrupt(cut)
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"skipping {done}" in again.stdout + again.stderr and _stamps(done) == before
    assert _status(cut) == "completed" and (cut / "results.json").is_file()
    assert len([p for p in sweep.iterdir() if is_set_aside(p)]) == 1
    changed = subprocess.run(cmd + ["trainer.max_epochs=2"], capture_output=True, text=True, timeout=900,
                             cwd=tmp_path)
    assert changed.returncode == 1 and "`trainer.max_epochs`: 1 → 2" in changed.stderr
