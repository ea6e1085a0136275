"""Every ``mta-*`` command line in the README's code blocks runs, at tiny size, so the README cannot drift.

Each line is taken as written (comments dropped, ``[optional]`` parts kept, ``<run>`` replaced by the run the
first plain ``mta-train`` line wrote) and run as a subprocess with the tiny overrides of its command appended
(Hydra applies the last value of a key, so these shrink the data and the training without hiding any key the
README uses: an unknown or mistyped key still fails).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"
MODULES = {"mta-train": "mta_plugin.cli.train", "mta-eval": "mta_plugin.cli.evaluate",
           "mta-export": "mta_plugin.cli.export", "mta-inspect": "mta_plugin.cli.inspect",
           "mta-cache-text": "mta_plugin.cli.cache_text"}
DATA = ["data.generate_if_missing.num_scenes=3", "data.generate_if_missing.samples_per_scene=2",
        "data.image_size=[96,54]", "data.data_root={tmp}/data"]
TEXT = ["mta.text_encoder.kind=hashing", "+mta.text_encoder.dim=32"]
TINY = {
    "mta-train": [*DATA, *TEXT, "trainer.max_epochs=1", "trainer.limit_train_batches=2", "trainer.limit_val_batches=1",
                  "evaluate.bev_samples=0", "export.onnx=false", "trainer.enable_progress_bar=false"],
    "mta-eval": ["bev_samples=0"],
    "mta-export": ["onnx=false"],
    "mta-inspect": [*DATA],
    "mta-cache-text": [*DATA, *TEXT, "mta.text_cache_dir={tmp}/cache_text"],
}


def readme_commands(text: str) -> list[list[str]]:
    """The ``mta-*`` commands of the fenced code blocks of ``text``, as argument lists."""
    commands: list[list[str]] = []
    inside = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            inside = not inside
            continue
        for part in line.split("&&") if inside else ():
            if part.split(maxsplit=1)[:1] not in ([c] for c in MODULES):
                continue
            words = [w.strip("[]") for w in shlex.split(part, comments=True) if w not in ("[", "]")]
            if words not in commands:  # the same line twice (e.g. plain `mta-train`) runs once
                commands.append(words)
    return commands


def test_the_readme_has_the_commands_the_issue_names():
    commands = [" ".join(c) for c in readme_commands(README.read_text())]
    for expected in ("mta-train", "mta-train ckpt_path=outputs/demo/<run>/checkpoints/last.ckpt",
                     "mta-train trainer.max_steps=200", "mta-train -m experiment=ablation_layer"):
        assert expected in commands, expected
    assert not any("model.metrics.meteor" in c or "+trainer.max_steps" in c for c in commands)
    assert any('mta.bla.tap.module="stack.caption_head.visual_blocks.{layer_index}"' in c for c in commands)


def _first_run(tmp: Path) -> Path:
    runs = sorted(p.parent for p in (tmp / "outputs" / "demo").glob("*/results.json"))
    assert runs, "no demo run yet: the README must train before it evaluates"
    return runs[0]  # the first demo run (a later resume line writes a run of its own)


@pytest.mark.slow
def test_every_readme_command_runs(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("MTA_DATA_ROOT", None)
    env.pop("MTA_TEXT_CACHE", None)
    sweeps = 0
    for words in readme_commands(README.read_text()):
        command, args = words[0], words[1:]
        if any("<run>" in a for a in args):
            run = _first_run(tmp_path)
            args = [a.replace("outputs/demo/<run>", str(run)) for a in args]
        multirun = "-m" in args
        extra = [a.format(tmp=tmp_path) for a in TINY[command]]
        if multirun:
            sweeps += 1
            extra.append(f"hydra.sweep.dir={tmp_path / 'multirun' / str(sweeps)}")
        out = subprocess.run([sys.executable, "-m", MODULES[command], *args, *extra], capture_output=True,
                             text=True, timeout=900, cwd=tmp_path, env=env)
        assert out.returncode == 0, (words, out.stderr[-3000:])
        if multirun:
            runs = sorted((tmp_path / "multirun" / str(sweeps)).glob("*/results.json"))
            expected = {"experiment=ablation_layer": 3, "experiment=ablation_heads": 4}.get(args[-1])
            assert expected is None or len(runs) == expected, (words, runs)
            assert all(json.loads(r.read_text())["global_step"] == 2 for r in runs)
