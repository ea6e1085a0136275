"""CaptionCoherence in the reference module: built behind `metrics.coherence`, reported by evaluation."""

from __future__ import annotations

import json
import math
import warnings

import pytest
import torch

from mta_plugin.errors import MTAConfigError
from mta_plugin.metrics import COHERENCE_METRICS, CaptionCoherence
from tests.reference._reference_helpers import SMALL_HW, TINY, corpus_of, make_batch


def _module(batch: dict, **metrics):
    from mta_plugin.reference.lit import ReferenceLitModule

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a tokenizer from `caption_corpus` is not saved: fine here
        return ReferenceLitModule(stack={"preset": "demo", **TINY}, caption_corpus=corpus_of(batch),
                                  generation={"max_new_tokens": 6},
                                  metrics={"detection": False, "gt_box_captions": False, **metrics})


@pytest.fixture(scope="module")
def batch() -> dict:
    b = make_batch(2, (3, 2), seed=5, **SMALL_HW)
    b["gt_num_pts"] = [torch.ones(len(x), dtype=torch.long) for x in b["gt_boxes"]]
    return b


def test_build_metrics_has_coherence_by_default_and_not_when_off(batch):
    assert type(_module(batch).build_metrics()["coherence"]) is CaptionCoherence
    assert "coherence" not in _module(batch, coherence=False).build_metrics()
    with pytest.raises(MTAConfigError, match=r"`metrics.coherence` to be true or false, got 'yes'"):
        _module(batch, coherence="yes")


def test_evaluate_module_reports_the_coherence_keys_and_they_survive_json(batch, tmp_path):
    from mta_plugin._fileio import atomic_write_json
    from mta_plugin.cli._app import RUN_JSON
    from mta_plugin.reference.evaluation import evaluate_module

    torch.manual_seed(0)
    module = _module(batch)
    result = evaluate_module(module, [batch], keep_samples=0, progress=False)
    assert set(COHERENCE_METRICS) <= set(result.metrics)
    captions = result.metrics["coherence/captions"]
    assert captions == module.stack.num_predictions * 2  # every captioned prediction of the two samples
    for fact in ("class", "direction", "distance"):
        value, count = result.metrics[f"coherence/{fact}"], result.metrics[f"coherence/{fact}_count"]
        assert 0 <= count <= captions
        assert math.isnan(value) if count == 0 else 0.0 <= value <= 1.0
    path = atomic_write_json(tmp_path / "results.json", {"metrics": result.metrics}, **RUN_JSON)
    stored = json.loads(path.read_text())["metrics"]
    assert all(stored[k] is None or stored[k] == result.metrics[k] for k in COHERENCE_METRICS)
    assert "coherence" not in _module(batch, coherence=False).build_metrics()
