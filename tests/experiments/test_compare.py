"""`mta-compare` on hand-written sweeps with known numbers, its errors, and one real tiny multirun end to end."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mta_plugin.cli.compare import METRICS, RESAMPLES, bootstrap_ci, compare, main
from mta_plugin.errors import DataFormatError, MTAError
from tests.experiments._bootstrap_reference import exact_percentile_interval

# (arm, seed) -> (mAP, CIDEr@0.5); NDS = mAP + 0.1 everywhere
NUMBERS = {
    ("disabled", 0): (0.20, 1.00), ("disabled", 1): (0.30, 1.20), ("disabled", 2): (0.25, 0.80),
    ("default", 0): (0.26, 1.10), ("default", 1): (0.31, 1.50), ("default", 2): (0.28, 0.70),
}


def _write_run(folder: Path, arm: str, seed: int, numbers: tuple[float, float] | None, extra: list[str] = ()):
    folder.mkdir(parents=True)
    (folder / ".hydra").mkdir()
    if numbers is None:
        return
    mAP, cider = numbers
    payload = {"mta": {"enabled": arm != "disabled"}, "overrides": [f"mta={arm}", f"seed={seed}", "experiment=compare",
                                                                    *extra],
               "metrics": {"mAP": mAP, "NDS": mAP + 0.1, "CIDEr@0.5": cider, "AP/car": None}}
    (folder / "results.json").write_text(json.dumps(payload))


def _sweep(tmp_path: Path, numbers=NUMBERS) -> Path:
    sweep = tmp_path / "sweep"
    for i, ((arm, seed), values) in enumerate(sorted(numbers.items())):
        _write_run(sweep / str(i), arm, seed, values)
    (sweep / "multirun.yaml").write_text("hydra: {}\n")
    return sweep


def _rows(result: dict) -> dict:
    return {(row["arm"], row["metric"]): row for row in result["rows"]}


def test_means_stds_and_paired_differences_match_a_hand_computation(tmp_path):
    result = compare(_sweep(tmp_path), metrics=["mAP", "NDS", "CIDEr@0.5"])
    rows = _rows(result)
    assert result["baseline"] == "mta=disabled"
    base, mta = rows[("mta=disabled", "mAP")], rows[("mta=default", "mAP")]
    assert base["mean"] == pytest.approx(0.25) and base["std"] == pytest.approx(0.05)  # (.2, .3, .25): sd 0.05
    assert mta["mean"] == pytest.approx((0.26 + 0.31 + 0.28) / 3)
    assert mta["std"] == pytest.approx(np.std([0.26, 0.31, 0.28], ddof=1))
    assert mta["diff_mean"] == pytest.approx((0.06 + 0.01 + 0.03) / 3) and mta["n_pairs"] == 3
    cider = rows[("mta=default", "CIDEr@0.5")]
    assert cider["diff_mean"] == pytest.approx((0.10 + 0.30 - 0.10) / 3)
    # the percentile bootstrap of the mean of the paired differences, computed exactly by enumeration
    # (test_compare_bootstrap.py): with three pairs the lowest and highest means have probability 1/27 > 2.5 %
    assert (mta["ci_low"], mta["ci_high"]) == pytest.approx(exact_percentile_interval([0.06, 0.01, 0.03]))
    assert 0.01 <= mta["ci_low"] <= mta["diff_mean"] <= mta["ci_high"] <= 0.06
    assert "diff_mean" not in base and rows[("mta=default", "NDS")]["diff_mean"] == pytest.approx(mta["diff_mean"])


def test_bootstrap_bounds_of_two_pairs_are_the_two_differences():
    # two paired differences a < b: resample means are a, (a+b)/2, b with probability 1/4, 1/2, 1/4, so the
    # 2.5th and 97.5th percentiles are a and b exactly
    assert bootstrap_ci([0.1, 0.5]) == pytest.approx((0.1, 0.5))
    assert bootstrap_ci([0.2, 0.2, 0.2]) == pytest.approx((0.2, 0.2))
    assert bootstrap_ci([1.0, 2.0], seed=3) == bootstrap_ci([1.0, 2.0], seed=3)


def test_a_single_pair_has_no_interval_and_no_star(tmp_path):
    numbers = {**NUMBERS, ("bla_only", 0): (0.5, 2.0)}  # one seed of a third arm
    rows = _rows(compare(_sweep(tmp_path, numbers), metrics=["mAP"], allow_unpaired=True))
    row = rows[("mta=bla_only", "mAP")]
    assert row["n_pairs"] == 1 and row["diff_mean"] == pytest.approx(0.3)
    assert np.isnan(row["ci_low"]) and np.isnan(row["ci_high"])
    table = (tmp_path / "sweep" / "summary.md").read_text()
    line = next(x for x in table.splitlines() if x.startswith("| mta=bla_only") and "[" in x)
    assert "*" not in line


def test_files_are_written_and_agree(tmp_path, capsys):
    sweep = _sweep(tmp_path)
    main([str(sweep), "--metrics", "mAP", "CIDEr@0.5", "mAP/rare"])
    assert "mta=default" in capsys.readouterr().out
    table = list(csv.DictReader((sweep / "summary.csv").open()))
    assert [(r["arm"], r["metric"]) for r in table] == [
        ("mta=disabled", "mAP"), ("mta=disabled", "CIDEr@0.5"), ("mta=default", "mAP"), ("mta=default", "CIDEr@0.5")]
    assert float(table[2]["diff_mean"]) == pytest.approx(1 / 30) and table[0]["diff_mean"] == ""
    md = (sweep / "summary.md").read_text()
    assert "mta=disabled (baseline)" in md and "0.2500 ± 0.0500 (n=3)" in md
    assert "Not reported by any run: mAP/rare" in md and f"{RESAMPLES} resamples" in md
    assert (sweep / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_empty_directory_is_refused(tmp_path):
    (tmp_path / "notes").write_text("x")
    with pytest.raises(DataFormatError, match="found none"):
        compare(tmp_path)


def test_runs_without_results_are_counted_and_named(tmp_path):
    sweep = _sweep(tmp_path)
    _write_run(sweep / "6", "default", 3, None)
    _write_run(sweep / "7", "disabled", 3, None)
    with pytest.raises(DataFormatError, match=r"2 of 8 without one: 6, 7"):
        compare(sweep)
    result = compare(sweep, allow_missing=True, metrics=["mAP"])
    assert len(result["missing"]) == 2
    assert "2 run(s) without results.json left out: 6, 7" in (sweep / "summary.md").read_text()


def test_unpaired_seeds_are_refused_unless_allowed(tmp_path):
    numbers = dict(NUMBERS)
    del numbers[("default", 2)]
    sweep = _sweep(tmp_path, numbers)
    with pytest.raises(MTAError, match=r"unpaired seeds \['2'\]"):
        compare(sweep)
    row = _rows(compare(sweep, allow_unpaired=True, metrics=["mAP"]))[("mta=default", "mAP")]
    assert row["n_pairs"] == 2 and row["diff_mean"] == pytest.approx((0.06 + 0.01) / 2)


def test_runs_without_the_pairing_key_or_a_baseline_are_refused(tmp_path):
    sweep = _sweep(tmp_path)
    with pytest.raises(MTAError, match="`repeat`"):
        compare(sweep, pair_key="repeat")
    with pytest.raises(MTAError, match="one of"):
        compare(sweep, baseline="mta=nothing")
    assert compare(sweep, baseline="mta=default", metrics=["mAP"])["baseline"] == "mta=default"


def test_overrides_come_from_hydra_when_results_lack_them(tmp_path):
    sweep = _sweep(tmp_path)
    for i, (arm, seed) in enumerate(sorted(NUMBERS)):
        payload = json.loads((sweep / str(i) / "results.json").read_text())
        del payload["overrides"]
        (sweep / str(i) / "results.json").write_text(json.dumps(payload))
        (sweep / str(i) / ".hydra" / "overrides.yaml").write_text(f"- mta={arm}\n- seed={seed}\n")
    assert _rows(compare(sweep, metrics=["mAP"]))[("mta=default", "mAP")]["n_pairs"] == 3


@pytest.mark.slow
def test_a_real_tiny_compare_multirun(tmp_path):
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "mta_plugin.cli.train", "-m", "experiment=compare", "mta=disabled,default", "seed=0,1",
           f"hydra.sweep.dir={sweep}", f"data.data_root={tmp_path / 'data'}", f"mta.text_cache_dir={tmp_path / 'c'}",
           "data.generate_if_missing.num_scenes=4", "data.generate_if_missing.samples_per_scene=2",
           "data.image_size=[96,54]", "trainer.max_epochs=1", "trainer.limit_train_batches=2",
           "trainer.limit_val_batches=1", "evaluate.bev_samples=0", "export.enabled=false",
           "mta.text_encoder.kind=hashing", "+mta.text_encoder.dim=32"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    done = subprocess.run([sys.executable, "-m", "mta_plugin.cli.compare", str(sweep)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    table = list(csv.DictReader((sweep / "summary.csv").open()))
    assert {r["arm"] for r in table} == {"mta=disabled", "mta=default"}
    # the coherence fractions are NaN (null, not reported) when a 2-batch model's captions state no class,
    # direction or distance; every other metric is reported
    coherence = {m for m in METRICS if m.startswith("coherence/")}
    assert set(METRICS) - coherence <= {r["metric"] for r in table} <= set(METRICS)
    rows = [r for r in table if r["metric"] not in coherence]  # a NaN fraction leaves its run out (n = 1)
    assert all(r["n"] == "2" for r in rows) and all(r["n_pairs"] == "2" for r in rows if r["baseline"] == "False")
    summary = (sweep / "summary.md").read_text()
    assert "## Noise floor" in summary and "Every run at torch_threads = 1." in summary
    assert "noise floor (baseline std over seeds):" in done.stdout
    assert sorted(p.name for p in sweep.iterdir() if p.is_dir()) == [  # run folders named by their overrides
        "mta=default,seed=0", "mta=default,seed=1", "mta=disabled,seed=0", "mta=disabled,seed=1"]


def test_metrics_from_a_re_evaluation_replace_and_extend_the_runs_own(tmp_path):
    sweep = _sweep(tmp_path)
    for i, (arm, seed) in enumerate(sorted(NUMBERS)):
        (sweep / str(i) / "eval").mkdir()
        # the re-evaluation moves CIDEr@0.5 by +1 for the MTA arm only and adds a new metric
        cider = NUMBERS[(arm, seed)][1] + (1.0 if arm == "default" else 0.0)
        payload = {"metrics": {"CIDEr@0.5": cider, "coherence/class": 0.5 + 0.1 * seed}}
        (sweep / str(i) / "eval" / "results.json").write_text(json.dumps(payload))
    result = compare(sweep, metrics=["mAP", "CIDEr@0.5", "coherence/class"], metrics_from=Path("eval/results.json"))
    rows = _rows(result)
    assert rows[("mta=default", "mAP")]["diff_mean"] == pytest.approx((0.06 + 0.01 + 0.03) / 3)  # kept
    assert rows[("mta=default", "CIDEr@0.5")]["diff_mean"] == pytest.approx(1.0 + (0.10 + 0.30 - 0.10) / 3)
    assert rows[("mta=disabled", "coherence/class")]["mean"] == pytest.approx(0.6)
    assert rows[("mta=default", "coherence/class")]["diff_mean"] == pytest.approx(0.0)
    assert "eval/results.json" in (sweep / "summary.md").read_text()
    (sweep / "0" / "eval" / "results.json").unlink()
    with pytest.raises(DataFormatError, match=r"results.json and eval/results.json, got 1 of 6 without them: 0"):
        compare(sweep, metrics=["mAP"], metrics_from=Path("eval/results.json"))
    with pytest.raises(DataFormatError, match="relative to each run folder"):
        compare(sweep, metrics=["mAP"], metrics_from=tmp_path / "eval.json")
