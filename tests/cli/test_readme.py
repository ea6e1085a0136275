"""Every ``mta-*`` command line in the README's code blocks runs, at tiny size, so the README cannot drift; every
``mta-*`` / ``python -m`` line of a ``bash`` block in ``docs/*.md`` is composed and checked, and those of blocks
marked ``bash run`` run at tiny size too.

Each line is taken as written (comments dropped, ``[optional]`` parts kept, ``<run>`` replaced by the run the
first plain ``mta-train`` line wrote) and run through the command's real entry point (``main()`` with that
``sys.argv``, Hydra parsing included) with the tiny overrides of its command appended (Hydra applies the last
value of a key, so these shrink the data and the training without hiding any key the README uses: an unknown or
mistyped key still fails; a sweep runs one seed of its seed list). All lines run one after the other in one
subprocess, so torch and Lightning are imported once, not once per line.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
MODULES = {"mta-train": "mta_plugin.cli.train", "mta-eval": "mta_plugin.cli.evaluate",
           "mta-export": "mta_plugin.cli.export", "mta-inspect": "mta_plugin.cli.inspect",
           "mta-cache-text": "mta_plugin.cli.cache_text"}
DATA = ["data.generate_if_missing.num_scenes=3", "data.generate_if_missing.samples_per_scene=2",
        "data.image_size=[96,54]", "data.data_root={tmp}/data"]
TEXT = ["mta.text_encoder.kind=hashing", "+mta.text_encoder.dim=32"]
TINY = {
    "mta-train": [*DATA, *TEXT, "trainer.max_epochs=1", "trainer.limit_train_batches=2", "trainer.limit_val_batches=1",
                  "evaluate.bev_samples=0", "export.enabled=false", "trainer.enable_progress_bar=false"],
    "mta-eval": ["bev_samples=0"],
    "mta-export": ["onnx=false"],  # torch.export and its parity check still run
    "mta-inspect": [*DATA],
    "mta-cache-text": [*DATA, *TEXT, "mta.text_cache_dir={tmp}/cache_text"],
}

STAGES = ["stages.caption_lm.steps=5", "stages.caption_lm.batch_size=8", "stages.detector.epochs=1"]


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


# Runs command lines one after the other in one process, each through its command's `main()` under its own argv
# (and the environment its doc names: PYTHONPATH entries go on sys.path); prints LINE OK per line.
RUNNER = """
import importlib, json, os, sys
from hydra.core.global_hydra import GlobalHydra
for module, argv, env in json.loads(sys.argv[1]):
    for key, value in env.items():
        if key == "PYTHONPATH":
            sys.path.insert(0, value)
        else:
            os.environ[key] = value
    sys.argv = argv
    code = 0
    try:
        importlib.import_module(module).main()
    except SystemExit as exit:
        code = exit.code or 0
    finally:
        GlobalHydra.instance().clear()
    if code != 0:
        print("LINE FAILED", argv, "exit", code, file=sys.stderr)
        sys.exit(3)
    print("LINE OK", json.dumps(argv), flush=True)
"""


def _first_run(tmp: Path) -> Path:
    runs = sorted(p.parent for p in (tmp / "outputs" / "demo").glob("*/results.json"))
    assert runs, "no demo run yet: the README must train before it evaluates"
    return runs[0]  # the first demo run (a later resume line writes a run of its own)


def _lines(tmp: Path, commands: list[list[str]]) -> list[tuple[str, list[str]]]:
    lines, sweeps = [], 0
    for words in commands:
        command, args = words[0], words[1:]
        extra = [a.format(tmp=tmp) for a in TINY[command]]
        if any(a.startswith("experiment=paper_regime") for a in args):  # its stages at tiny size too
            extra += STAGES
        if "-m" in args:
            sweeps += 1
            # one seed of a seed sweep (experiment=compare: 4 arms, not 4 x 5 runs); a run's keys are unchanged
            extra += ["trainer.limit_train_batches=1", f"hydra.sweep.dir={tmp / 'multirun' / str(sweeps)}", "seed=0"]
        lines.append((MODULES[command], [command, *args, *extra]))
    return lines


@pytest.mark.slow
def test_every_readme_command_runs(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("MTA_DATA_ROOT", None)
    env.pop("MTA_TEXT_CACHE", None)
    commands = readme_commands(README.read_text())
    # the lines that need a trained run go after the first train line has run
    first, later = [c for c in commands if not any("<run>" in a for a in c)], [
        c for c in commands if any("<run>" in a for a in c)]

    def run(lines: list[tuple[str, list[str]]]) -> None:
        out = subprocess.run([sys.executable, "-c", RUNNER, json.dumps([(m, a, {}) for m, a in lines])],
                             capture_output=True, text=True, timeout=1500, cwd=tmp_path, env=env)
        assert out.returncode == 0, out.stderr[-4000:]
        assert out.stdout.count("LINE OK") == len(lines), out.stdout[-2000:]

    run(_lines(tmp_path, first))
    demo = _first_run(tmp_path)
    run(_lines(tmp_path, [[a.replace("outputs/demo/<run>", str(demo)) for a in c] for c in later]))
    for sweep, expected in ((1, 3), (2, 4)):  # ablation_layer: ℓ ∈ {1, 4, 8}; ablation_heads: 4 variants
        results = sorted((tmp_path / "multirun" / str(sweep)).glob("*/results.json"))
        assert len(results) == expected, results
        assert all(json.loads(r.read_text())["global_step"] == 1 for r in results)
    resumed = [json.loads(p.read_text()) for p in (tmp_path / "outputs" / "demo").glob("*/results.json")]
    assert any(r.get("resumed_from") == str(demo / "checkpoints" / "last.ckpt") for r in resumed)


# ------------------------------------------------------------------------------------------------- docs/*.md
COMMAND_LINE = re.compile(r"^(?:[A-Z_][A-Z0-9_]*=\S+\s+)*(mta-[a-z-]+|python3? -m \S+)")
OTHER_COMMANDS = ("mta-compare", "mta-make-synthetic")


@dataclass
class DocCommand:
    """One command line of a doc: where, its environment prefix, its words, and whether its block runs."""

    where: str
    env: dict[str, str]
    words: list[str]
    run: bool
    block: str = "bash"


def doc_commands(path: Path) -> list[DocCommand]:
    """The command lines (``mta-*``, ``python -m``) of the fenced blocks of ``path``, continuations joined (each
    with its block's language: only ``bash`` blocks are checked, and a test refuses a command in any other)."""
    found: list[DocCommand] = []
    info, inside, pending = "", False, ""
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.lstrip().startswith("```"):
            inside, info = (not inside), line.strip()[3:].strip()
            continue
        if not inside:
            continue
        text = pending + line.strip()
        if text.endswith("\\"):
            pending = text[:-1] + " "
            continue
        pending = ""
        for part in text.split("&&"):
            part = part.strip()
            if not COMMAND_LINE.match(part):
                continue
            words = [w[1:-1] if w.startswith("[") and w.endswith("]") and "=" in w else w  # `[optional]` part
                     for w in shlex.split(part, comments=True) if w not in ("[", "]")]
            env = {}
            while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S+", words[0]):
                key, _, value = words.pop(0).partition("=")
                env[key] = value
            found.append(DocCommand(f"{path.name}:{number}", env, words, info.split()[1:2] == ["run"],
                                    (info.split() or [""])[0]))
    return found


def _all_doc_commands() -> list[DocCommand]:
    return [c for path in [README, *DOCS] for c in doc_commands(path) if c.block == "bash"]


def _hydra_overrides(args: list[str]) -> list[str]:
    """The overrides to compose: a sweep's first value, no ``hydra.*`` key (the compose API takes none)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides([a for a in args if a != "-m"])
    out = []
    for override, text in zip(parsed, [a for a in args if a != "-m"]):
        if override.key_or_group.startswith("hydra.") or override.key_or_group == "hydra":
            continue
        if override.is_sweep_override():
            first = next(iter(override.sweep_string_iterator()))
            text = f"{override.get_key_element()}={first}"
        out.append(text)
    return out


def check_doc_command(command: DocCommand, tmp: Path) -> None:
    """Compose and check one doc command the way the command itself would, without running it."""
    import importlib.util

    from hydra import compose, initialize_config_module
    from omegaconf import open_dict

    from mta_plugin.cli._validate import validate_config

    name, args = command.words[0], [a.replace("<run>", "run") for a in command.words[1:]]
    if name.startswith("python"):
        module = args[1]
        if module in MODULES.values():  # `python -m mta_plugin.cli.train ...` is that command
            name, args = next(k for k, v in MODULES.items() if v == module), args[2:]
        else:
            assert importlib.util.find_spec(module) is not None, f"{command.where}: no module {module}"
            return
    if name == "mta-compare":
        from mta_plugin.cli.compare import parse_args

        parse_args(args)
        return
    if name == "mta-make-synthetic":
        from mta_plugin.data.synthetic.cli import build_parser

        build_parser().parse_args(args)
        return
    assert name in MODULES, f"{command.where}: unknown command {name}"
    config = MODULES[name].rsplit(".", 1)[1].replace("evaluate", "eval")
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose(config, overrides=_hydra_overrides(args))
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp / "out")
    validate_config(cfg, config)


@pytest.mark.parametrize("command", _all_doc_commands(), ids=lambda c: f"{c.where} {' '.join(c.words)[:60]}")
def test_every_doc_command_composes_and_passes_the_checks(command, tmp_path, monkeypatch):
    for key, value in command.env.items():
        if key == "PYTHONPATH":
            monkeypatch.syspath_prepend(str(ROOT / value))
        else:
            monkeypatch.setenv(key, value)
    try:
        check_doc_command(command, tmp_path)
    finally:
        _forget_example_objectives()


def _forget_example_objectives() -> None:
    from mta_plugin.objectives import registered_objectives, unregister_objective

    for name in set(registered_objectives()) - {"bla", "dca"}:
        unregister_objective(name)
    for module in [m for m in sys.modules if m == "third_objective"]:
        del sys.modules[module]


def test_no_doc_has_a_command_outside_a_bash_block():
    outside = [f"{c.where}: {' '.join(c.words)}" for path in [README, *DOCS] for c in doc_commands(path)
               if c.block != "bash"]
    assert outside == []


def test_the_docs_have_commands_and_the_checks_see_a_bad_one(tmp_path):
    commands = _all_doc_commands()
    assert len(commands) >= 20 and any(c.run for c in commands)
    assert {c.where.split(":")[0] for c in commands} >= {"README.md", "configuration.md", "experiments.md"}
    bad = DocCommand("x.md:1", {}, ["mta-train", "+trainer.max_epoch=abc"], False)
    with pytest.raises(Exception, match="max_epoch"):
        check_doc_command(bad, tmp_path)




@pytest.mark.slow
def test_every_doc_command_marked_to_run_runs(tmp_path):
    marked = [c for c in _all_doc_commands() if c.run]
    assert marked and all(c.words[0] in MODULES and "-m" not in c.words for c in marked)
    lines = []
    for command, (module, argv) in zip(marked, _lines(tmp_path, [c.words for c in marked])):
        env = {k: str(ROOT / v) if k == "PYTHONPATH" else v for k, v in command.env.items()}
        lines.append((module, [*argv, f"mta.text_cache_dir={tmp_path / 'cache'}"], env))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("MTA_DATA_ROOT", None)
    out = subprocess.run([sys.executable, "-c", RUNNER, json.dumps(lines)], capture_output=True, text=True,
                         timeout=1500, cwd=tmp_path, env=env)
    assert out.returncode == 0, out.stderr[-4000:]
    assert out.stdout.count("LINE OK") == len(lines), out.stdout[-2000:]
