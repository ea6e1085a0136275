"""The mutation check's definitions still apply to this tree (``tools/mutation_check.py``; the check itself is
run by hand or in a long CI job, see docs/testing.md). A refactor that moves the code a mutation breaks makes a
test here fail, naming the mutation to rewrite, instead of leaving a mutation that silently tests nothing."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("mutation_check", ROOT / "tools" / "mutation_check.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["mutation_check"] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


MC = _load()


def test_every_mutation_applies_to_this_tree():
    assert MC.check_definitions(ROOT) == []


@pytest.mark.parametrize("mutation", MC.MUTATIONS, ids=lambda m: m.name)
def test_each_mutation_changes_its_file_into_valid_python(mutation, tmp_path):
    source = ROOT / mutation.path
    (tmp_path / mutation.path).parent.mkdir(parents=True)
    (tmp_path / mutation.path).write_text(source.read_text(encoding="utf-8"), encoding="utf-8")
    mutation.apply(tmp_path)
    mutated = (tmp_path / mutation.path).read_text(encoding="utf-8")
    assert mutated != source.read_text(encoding="utf-8") and mutation.new in mutated
    compile(mutated, mutation.path, "exec")
    assert mutation.tests and all((ROOT / f).is_file() for f in mutation.test_files())


def test_a_mutation_whose_source_is_gone_fails_loudly(tmp_path):
    gone = MC.Mutation(name="gone", path="src/x.py", old="a = 1\n", new="a = 2\n", tests=("tests/x.py",),
                       why="nothing")
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "x.py").write_text("a = 3\n")
    with pytest.raises(MC.MutationError, match=r"`gone`: expected its source text exactly once .* found it 0 times"):
        gone.apply(tmp_path)
    (tmp_path / "src" / "x.py").write_text("a = 1\na = 1\n")
    assert "found it 2 times" in gone.problem(tmp_path)
    assert MC.check_definitions(tmp_path, [gone]) and "does not exist" in MC.Mutation(
        name="nofile", path="src/y.py", old="a", new="b", tests=(), why="").problem(tmp_path)
