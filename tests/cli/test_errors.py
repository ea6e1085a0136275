"""Every CLI prints the plugin's message and hint first and exits 1, without a traceback; failed runs say so."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

MODULES = {"mta-train": "train", "mta-eval": "evaluate", "mta-export": "export", "mta-inspect": "inspect",
           "mta-cache-text": "cache_text"}


def _run(command: str, args: list[str], tmp_path, full_error: bool = False) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    if full_error:
        env["HYDRA_FULL_ERROR"] = "1"
    return subprocess.run([sys.executable, "-m", f"mta_plugin.cli.{MODULES[command]}", *args,
                           f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path, env=env)


@pytest.mark.parametrize(("command", "args", "first_line"), [
    ("mta-train", ["trainer.max_epochs=abc"],
     "mta-train: error: Expected `trainer.max_epochs` to be int or null, got 'abc' (str)."),
    ("mta-train", ["+ckpt_pth=last.ckpt"],
     "mta-train: error: Expected `ckpt_pth` to be a key of this command's config, got an unknown key."),
    # the same shell around every command: one case each (slow: each starts Python and imports torch)
    pytest.param("mta-eval", ["checkpoint=nothing.ckpt"], "mta-eval: error: Expected a checkpoint file at "
                 "`nothing.ckpt`", marks=pytest.mark.slow),
    pytest.param("mta-export", ["checkpoint=nothing.ckpt", "+onx=false"], "mta-export: error: Expected `onx` to be "
                 "a key", marks=pytest.mark.slow),
    pytest.param("mta-inspect", ["depth=deep"], "mta-inspect: error: Expected `depth` to be int or null, got 'deep'",
                 marks=pytest.mark.slow),
    pytest.param("mta-cache-text", ["batch_size=many"], "mta-cache-text: error: Expected `batch_size` to be int",
                 marks=pytest.mark.slow),
])
def test_a_user_error_is_two_lines_and_exit_1(command, args, first_line, tmp_path):
    out = _run(command, args, tmp_path)
    assert out.returncode == 1, out.stderr[-2000:]
    lines = out.stderr.strip().splitlines()
    assert lines[0].startswith(first_line), out.stderr[-2000:]
    assert lines[1].startswith("HINT: ") and len(lines) == 2, out.stderr[-2000:]
    assert "Traceback" not in out.stderr + out.stdout
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["status"] == "failed" and status["command"] == command and "Expected" in status["error"]
    assert (tmp_path / "run" / "FAILED").read_text().startswith(f"{command} failed: ")


@pytest.mark.slow
def test_a_truncated_checkpoint_is_named_as_such(tmp_path):
    (tmp_path / "cut.ckpt").write_bytes(b"PK\x03\x04" + b"\x00" * 64)
    out = _run("mta-eval", [f"checkpoint={tmp_path / 'cut.ckpt'}"], tmp_path)
    assert out.returncode == 1
    first = out.stderr.strip().splitlines()[0]
    assert "cut.ckpt" in first and "truncated" in first and "allow_pickle" not in out.stderr


def test_hydra_full_error_shows_the_traceback(tmp_path):
    out = _run("mta-train", ["trainer.max_epochs=abc"], tmp_path, full_error=True)
    assert out.returncode == 1 and "Traceback" in out.stderr and "MTAConfigError" in out.stderr
    assert json.loads((tmp_path / "run" / "status.json").read_text())["status"] == "failed"
