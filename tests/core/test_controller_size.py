"""The controller stays small: the ``MTA`` class is at most 300 lines (what each objective does is the
objective's; the optimizer side is ``mta_plugin.optim``'s; the shared step checks are ``StepBatch.gather``)."""

from __future__ import annotations

import ast
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "src" / "mta_plugin" / "core.py"


def test_the_mta_class_is_at_most_300_lines():
    tree = ast.parse(CORE.read_text())
    (node,) = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "MTA"]
    assert node.end_lineno - node.lineno + 1 <= 300
