"""The positive control's numbers in the README and docs/evaluating_mta.md are the committed runs' numbers.

The tables are regenerated here from `docs/results/2026-12-24/positive_control_sweep/runs/*/results.json` with the
same commands the docs name (`mta-compare ... --criteria`, `tools/paired_table.py`, `tools/salience_table.py`), so a
hand-edited or stale number in either page fails this test.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from mta_plugin.cli.compare import compare
from tests._scripts import load_script

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results" / "2026-12-24"
RUNS = RESULTS / "positive_control_sweep" / "runs"
METRICS = ["colour/forced_accuracy", "colour/probe_accuracy", "agreement/subset_caption_follows_detector",
           "GT-CIDEr", "GT-NLL", "mAP"]

pytestmark = pytest.mark.skipif(not RUNS.is_dir(), reason="the positive control's committed runs are not here")


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    out = tmp_path_factory.mktemp("positive_control")
    result = compare(RUNS, out=out, baseline="arm=baseline", criteria=ROOT / "docs" / "positive_control_criteria.yaml",
                     allow_missing=True, allow_unpaired=True)
    table = load_script("tools/paired_table.py").table(out / "summary.csv", METRICS)
    return result, table


@pytest.mark.parametrize("page", ["README.md", "docs/evaluating_mta.md"])
def test_the_pages_hold_the_regenerated_table(regenerated, page):
    _, table = regenerated
    text = (ROOT / page).read_text()
    for line in table.splitlines()[2:]:  # every arm's row, digit for digit
        assert line in text, f"{page} lacks the regenerated row {line!r}"


def test_the_reported_verdicts_are_the_rules_verdicts(regenerated):
    result, _ = regenerated
    verdicts = {rule["rule"]: rule["result"] for rule in result["criteria"]}
    passed = sum(v == "PASS" for v in verdicts.values())
    assert f"**{passed} of {len(verdicts)} PASS**" in (ROOT / "README.md").read_text()
    doc = (ROOT / "docs" / "evaluating_mta.md").read_text()
    assert f"**{passed}/{len(verdicts)} PASS**" in doc
    rows = {int(line.split("|")[1]): line.split("|")[-2].strip() for line in doc.splitlines()
            if line.startswith("| ") and line.split("|")[1].strip().isdigit()}
    for number, verdict in verdicts.items():
        assert rows[number].split(" ")[0] == verdict, f"rule {number}: docs {rows[number]!r}, rules {verdict}"


def test_the_salience_table_is_the_runs():
    tool = load_script("tools/salience_table.py")
    rows = tool.collect(RUNS, [RESULTS / "colour_salience_seeds01.json",
                               RESULTS / "colour_salience_baseline_seeds23.json"])
    assert len(rows) == 54
    text = (ROOT / "docs" / "evaluating_mta.md").read_text()
    for line in tool.table(rows).splitlines()[2:11]:  # the arms' rows, indented in the docs' list
        assert line in text, f"evaluating_mta.md lacks {line!r}"



def test_the_dose_check_is_its_runs(tmp_path):
    runs = RESULTS / "dose_check" / "runs"
    result = compare(runs, out=tmp_path, metrics=METRICS, baseline="arm=baseline",
                     criteria=ROOT / "docs" / "dose_check_criteria.yaml", allow_unpaired=True)
    assert [rule["result"] for rule in result["criteria"]] == ["PASS"]
    doc = (ROOT / "docs" / "evaluating_mta.md").read_text()
    assert "**the rule PASSes** (1/1)" in doc
    for line in load_script("tools/paired_table.py").table(tmp_path / "summary.csv", METRICS).splitlines()[2:]:
        assert line in doc, f"evaluating_mta.md lacks the dose check's row {line!r}"
    # the dose check's runs of the sweep's arms are the sweep's own
    for copy in runs.glob("arm=b*/results.json"):
        if copy.parent.name.startswith("arm=bla_colour_caption"):
            continue
        assert copy.read_bytes() == (RUNS / copy.parent.name / "results.json").read_bytes(), copy.parent.name
