"""tools/paired_table.py: the README's compact table, checked against the hand-known numbers of a synthetic sweep."""

from __future__ import annotations

import pytest

from mta_plugin.cli.compare import compare
from tests._scripts import load_script
from tests.experiments.test_criteria import _sweep


def _tool():
    return load_script("tools/paired_table.py")


def test_the_table_holds_the_paired_numbers(tmp_path):
    sweep = _sweep(tmp_path)
    compare(sweep, metrics=["colour/accuracy", "colour/nll"])
    text = _tool().table(sweep / "summary.csv", ["colour/accuracy", "colour/nll"], ["mta=bla_only"])
    lines = text.splitlines()
    assert len(lines) == 4  # header, rule, baseline, one arm
    # baseline: accuracy 0.40 + 0.01 s over s = 0..5: mean 0.425, std 0.0187
    assert lines[2].startswith("| mta=disabled (baseline, mean ± std) | 6 runs | 0.425 ± 0.019 |")
    # bla_only: +0.12 / +0.13 on alternate seeds: mean +0.125, every pair positive, exact p = 2/64
    assert "+0.125 (p 0.0312, d_z +" in lines[3] and lines[3].startswith("| mta=bla_only | 6 |")
    with pytest.raises(SystemExit, match="not in"):
        _tool().table(sweep / "summary.csv", ["colour/accuracy"], ["mta=absent"])
