"""tools/salience_table.py: Spearman against hand-ranked values, and the runs it reads from two sources."""

from __future__ import annotations

import json

import pytest

from tests._scripts import load_script


def _tool():
    return load_script("tools/salience_table.py")


def test_spearman_by_hand():
    spearman = _tool().spearman
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # one swap of neighbours among 4: 1 - 6 * (1 + 1) / (4 * 15) = 0.8
    assert spearman([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    # ties take their mean rank: x ranks (1.5, 1.5, 3), y ranks (1, 2, 3): r = 0.866...
    assert spearman([5, 5, 7], [1, 2, 3]) == pytest.approx(0.8660254, abs=1e-6)
    with pytest.raises(ValueError, match="same length"):
        spearman([1, 2], [1])


def _run(root, name, metrics):
    (root / name).mkdir(parents=True)
    (root / name / "results.json").write_text(json.dumps({"metrics": metrics}))


def test_collect_reads_results_and_benchmark_rows(tmp_path):
    runs = tmp_path / "runs"
    _run(runs, "arm=baseline,seed=0", {"colour/probe_variance_share": 0.02, "colour/probe_accuracy": 0.8,
                                       "colour/forced_accuracy": 0.4})
    _run(runs, "arm=oracle,seed=0", {"colour/probe_accuracy": 1.0, "colour/forced_accuracy": 1.0})
    extra = tmp_path / "rows.json"
    extra.write_text(json.dumps([{"checkpoint": "/x/arm=oracle,seed=0/checkpoints/last.ckpt", "share": 0.12,
                                  "probe": 1.0, "forced": 1.0, "objects": 7.0}]))
    rows = _tool().collect(runs, [extra])
    assert [(r["arm"], r["share"]) for r in rows] == [("baseline", 0.02), ("oracle", 0.12)]
    text = _tool().table(rows)
    assert "| baseline | 1 | 0.0200 | 0.800 | 0.400 |" in text  # one run: no spread
    with pytest.raises(SystemExit, match=r"arm=oracle,seed=0"):
        _tool().collect(runs)  # the oracle's run has no share and no row names it
