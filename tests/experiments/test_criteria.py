"""`mta-compare --criteria`: rules written before the results, PASS / FAIL with their numbers, and their errors."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml

from mta_plugin.cli.compare import compare, lower_is_better, main
from mta_plugin.errors import MTAConfigError

SEEDS = range(6)


def _numbers(arm: str, seed: int) -> dict[str, float]:
    """colour/accuracy and colour/nll per (arm, seed), chosen so every paired number is known by hand."""
    acc, nll = 0.40 + 0.01 * seed, 1.00 - 0.02 * seed
    if arm == "bla_only":  # +0.12 or +0.13 on every seed: mean +0.125, 6/6 > 0, p = 2/64
        acc, nll = acc + 0.12 + 0.01 * (seed % 2), nll - 0.10 - 0.02 * (seed % 2)
    if arm == "permuted":  # +0.01, −0.01, ...: mean 0, p = 1
        acc += 0.01 if seed % 2 == 0 else -0.01
    return {"colour/accuracy": acc, "colour/nll": nll}


def _sweep(tmp_path: Path, arms=("disabled", "bla_only", "permuted")) -> Path:
    sweep = tmp_path / "sweep"
    for arm in arms:
        for seed in SEEDS:
            folder = sweep / f"mta={arm},seed={seed}"
            folder.mkdir(parents=True)
            payload = {"mta": {"enabled": arm != "disabled"}, "metrics": _numbers(arm, seed),
                       "overrides": [f"mta={arm}", f"seed={seed}", "experiment=positive_control"]}
            (folder / "results.json").write_text(json.dumps(payload))
    return sweep


RULES = [
    {"name": "BLA teaches the colour", "arm": "mta=bla_only", "metric": "colour/accuracy", "min_diff": 0.10,
     "max_p": 0.05, "all_pairs": "positive", "min_pairs": 6},
    {"arm": "mta=bla_only", "metric": "colour/nll", "direction": "lower", "min_diff": 0.05, "all_pairs": "better"},
    {"arm": "mta=bla_only", "metric": "colour/nll", "min_diff": -0.05, "max_p": 0.05},
    {"name": "permuted must not help", "arm": {"mta": "permuted"}, "metric": "colour/accuracy", "expect": "fail",
     "min_diff": 0.10, "max_p": 0.05},
    {"arm": "mta=permuted,experiment=positive_control", "metric": "colour/accuracy", "max_abs_diff": 0.02},
    {"arm": "mta=bla_only", "metric": "colour/accuracy", "min_diff": 0.20},  # FAIL: +0.125 < 0.20
    {"arm": "mta=bla_only", "metric": "colour/nll", "direction": "higher", "max_p": 0.05},  # FAIL: a significant
    {"arm": "mta=bla_only", "metric": "colour/accuracy", "min_pairs": 7},  # harm is no gain; FAIL: 6 pairs
    {"arm": "mta=permuted", "metric": "colour/accuracy", "expect": "fail", "max_abs_diff": 0.02},  # FAIL: it holds
]


def _criteria(tmp_path: Path, rules=RULES, **top) -> Path:
    path = tmp_path / "criteria.yaml"
    path.write_text(yaml.safe_dump({**top, "rules": rules}, sort_keys=False))
    return path


def test_rules_pass_and_fail_by_hand_computed_numbers(tmp_path):
    sweep = _sweep(tmp_path)
    result = compare(sweep, metrics=["colour/accuracy"], criteria=_criteria(tmp_path, baseline="mta=disabled"))
    verdicts = result["criteria"]
    assert [v["passed"] for v in verdicts] == [True, True, True, True, True, False, False, False, False]
    first = verdicts[0]
    assert first["name"] == "BLA teaches the colour" and first["holds"]
    assert [text for text, _ in first["checks"]] == ["diff +0.125 ≥ +0.1", "p 0.03125 ≤ 0.05, diff > 0",
                                                      "6/6 > 0", "6 pairs ≥ 6"]
    assert verdicts[1]["checks"] == [("diff -0.11 ≤ -0.05", True), ("6/6 < 0", True)]
    assert verdicts[3]["expect"] == "fail" and not verdicts[3]["holds"]  # the control does not clear the bar
    assert verdicts[6]["checks"] == [("p 0.03125 ≤ 0.05, diff > 0", False)]  # p is small but on the harm side
    md = (sweep / "summary.md").read_text()
    assert "## Success criteria: 5/9 PASS" in md and "criteria.yaml" in md
    assert "| 1 | BLA teaches the colour | mta=bla_only | colour/accuracy | pass |" in md
    # the criteria's metric colour/nll joined --metrics, and it is marked as lower-is-better
    assert {r["metric"] for r in csv.DictReader((sweep / "summary.csv").open())} == {"colour/accuracy", "colour/nll"}
    assert "colour/nll ↓" in md
    assert "| mta=bla_only | colour/nll ↓ | 6 | -0.1100 |" in md and "| 0/6 > 0, 6 < 0 |" in md


def test_the_command_line_prints_the_verdicts(tmp_path, capsys):
    sweep = _sweep(tmp_path)
    main([str(sweep), "--metrics", "colour/accuracy", "--criteria", str(_criteria(tmp_path))])
    out = capsys.readouterr().out
    assert "criteria: 5/9 PASS (1 PASS, 2 PASS, 3 PASS, 4 PASS, 5 PASS, 6 FAIL, 7 FAIL, 8 FAIL, 9 FAIL)" in out


def test_a_cell_without_pairs_holds_nothing(tmp_path):
    sweep = _sweep(tmp_path)
    for seed in SEEDS:  # the arm's runs report no colour/nll
        path = sweep / f"mta=bla_only,seed={seed}" / "results.json"
        payload = json.loads(path.read_text())
        del payload["metrics"]["colour/nll"]
        path.write_text(json.dumps(payload))
    rules = [{"arm": "mta=bla_only", "metric": "colour/nll", "direction": "lower", "min_diff": 0.0},
             {"arm": "mta=bla_only", "metric": "colour/nll", "expect": "fail", "max_p": 0.05}]
    verdicts = compare(sweep, metrics=["colour/accuracy"], criteria=_criteria(tmp_path, rules))["criteria"]
    # no number is neither a gain nor, for the negative control, a "did not hold"
    assert [(v["holds"], v["passed"], v["result"]) for v in verdicts] == [(False, False, "NO DATA")] * 2
    assert verdicts[1]["checks"][-1] == ("no paired value (0 pairs)", False)


def test_a_metric_the_runs_name_without_a_number_is_no_data_not_an_error(tmp_path, capsys):
    sweep = _sweep(tmp_path)
    for folder in sweep.iterdir():  # e.g. a linear probe whose scene fold was empty: NaN, written as null
        payload = json.loads((folder / "results.json").read_text())
        payload["metrics"]["colour/probe_accuracy"] = None
        (folder / "results.json").write_text(json.dumps(payload))
    rules = [{"arm": "mta=bla_only", "metric": "colour/probe_accuracy", "min_diff": 0.1},
             {"arm": "mta=permuted", "metric": "colour/probe_accuracy", "expect": "fail", "min_diff": 0.1},
             {"arm": "mta=bla_only", "metric": "colour/accuracy", "min_diff": 0.1}]
    main([str(sweep), "--metrics", "colour/accuracy", "--criteria", str(_criteria(tmp_path, rules))])
    assert "criteria: 1/3 PASS (1 NO DATA, 2 NO DATA, 3 PASS)" in capsys.readouterr().out
    assert "**NO DATA**" in (sweep / "summary.md").read_text()
    with pytest.raises(MTAConfigError, match="metric the runs report, got 'colour/probe_acc'"):
        compare(sweep, metrics=["colour/accuracy"],
                criteria=_criteria(tmp_path, [{**rules[0], "metric": "colour/probe_acc"}]))


def test_a_partial_sweep_leaves_the_rules_of_arms_not_run_yet_as_no_data(tmp_path, capsys):
    sweep = _sweep(tmp_path, arms=("disabled", "bla_only"))  # "permuted" has not run yet
    rules = [{"arm": "mta=bla_only", "metric": "colour/accuracy", "min_diff": 0.1},
             {"arm": "mta=permuted", "metric": "colour/accuracy", "expect": "fail", "min_diff": 0.1}]
    with pytest.raises(MTAConfigError, match=r"matching no arm.*--allow-missing"):
        compare(sweep, metrics=["colour/accuracy"], criteria=_criteria(tmp_path, rules))
    main([str(sweep), "--metrics", "colour/accuracy", "--allow-missing", "--criteria", str(_criteria(tmp_path, rules))])
    assert "criteria: 1/2 PASS (1 PASS, 2 NO DATA)" in capsys.readouterr().out
    with pytest.raises(MTAConfigError, match="matching 2 arms"):  # an ambiguous arm is still an error
        compare(sweep, metrics=["colour/accuracy"], allow_missing=True,
                criteria=_criteria(tmp_path, [{**rules[0], "arm": "experiment=positive_control"}]))


@pytest.mark.parametrize(("change", "message"), [
    ({"top": {"thresholds": 1}}, r"unknown \['thresholds'\]"),
    ({"rule": {"max_pp": 0.05}}, r"rule 1 of criteria file .*unknown \['max_pp'\]"),
    ({"rule": {"arm": "mta=bla"}}, r"`arm` of rule 1 .*matching no arm. HINT: the arms are"),
    ({"rule": {"arm": "experiment=positive_control"}}, r"matching 3 arms"),
    ({"rule": {"arm": "mta=disabled"}}, "other than the baseline"),
    ({"rule": {"metric": "colour/acc"}}, r"metric the runs report, got 'colour/acc'. HINT: .*colour/accuracy"),
    ({"rule": {"direction": "up"}}, r"'higher' or 'lower', got 'up'"),
    ({"rule": {"direction": "lower", "min_diff": -0.1}}, r"≥ 0 with `direction: lower`"),
    ({"rule": {"all_pairs": "better", "min_diff": None}}, None),  # handled below (min_diff removed)
    ({"rule": {"expect": "maybe"}}, "'pass' or 'fail'"),
    ({"rule": {"max_p": 0}}, r"in \(0, 1\]"),
    ({"rule": {"min_pairs": 0}}, "positive int"),
    ({"rule": {"min_diff": "big"}}, "to be a number, got 'big'"),
    ({"top": {"baseline": "mta=permuted"}}, r"baseline of criteria file .*got `mta=disabled`"),
])
def test_bad_criteria_files_are_errors_naming_the_fault(tmp_path, change, message):
    sweep = _sweep(tmp_path)
    rule = {"arm": "mta=bla_only", "metric": "colour/accuracy", "min_diff": 0.1, **change.get("rule", {})}
    if message is None:  # all_pairs: better needs a direction, which a rule without min_diff lacks
        del rule["min_diff"]
        message = "a direction for `all_pairs: better`"
    with pytest.raises(MTAConfigError, match=message):
        compare(sweep, metrics=["colour/accuracy"], criteria=_criteria(tmp_path, [rule], **change.get("top", {})))


def test_criteria_files_that_are_not_rule_lists(tmp_path):
    sweep = _sweep(tmp_path)
    bad = tmp_path / "bad.yaml"
    for text, message in (("rules: [", "readable YAML"), ("- arm: x\n", "a mapping with `rules`"),
                          ("rules: []\n", "non-empty list"),
                          ("rules:\n- {arm: mta=bla_only, metric: colour/accuracy}\n", "at least one check"),
                          ("rules:\n- {metric: colour/accuracy, min_diff: 0.1}\n", "name its `arm`")):
        bad.write_text(text)
        with pytest.raises(MTAConfigError, match=message):
            compare(sweep, metrics=["colour/accuracy"], criteria=bad)
    with pytest.raises(MTAConfigError, match="readable YAML"):
        compare(sweep, metrics=["colour/accuracy"], criteria=tmp_path / "absent.yaml")


def test_lower_is_better_names():
    assert lower_is_better("GT-NLL") and lower_is_better("colour/nll") and lower_is_better("val/lm_loss")
    assert lower_is_better("mATE") and not lower_is_better("colour/accuracy") and not lower_is_better("GT-CIDEr")
