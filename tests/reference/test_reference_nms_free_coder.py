"""BEVFormer's NMS-free decoding against a hand-written re-implementation of its rules, and the two
box sets of ``predict`` (detections for the metrics, captioned pairs for dense captioning)."""

from __future__ import annotations

import math

import pytest
import torch

from mta_plugin.errors import DataFormatError, MTAConfigError, ShapeError
from mta_plugin.metrics import NuScenesDetection
from mta_plugin.reference import (
    BEVFORMER_POST_CENTER_RANGE,
    NMSFreeCoder,
    decode_detections,
    load_reference_stack,
    preset,
    save_reference_stack,
)
from mta_plugin.reference.detection_metric import ReferenceDetection
from tests.reference._reference_helpers import SMALL_HW, make_batch, tiny_model


def _by_hand(logits, codes, max_num, threshold, centre_range):
    """BEVFormer's NMSFreeCoder.decode_single, one (query, class) pair at a time in plain Python."""
    num_queries, num_classes = len(logits), len(logits[0])
    pairs = [(1.0 / (1.0 + math.exp(-logits[q][c])), q * num_classes + c)
             for q in range(num_queries) for c in range(num_classes)]
    pairs.sort(key=lambda p: -p[0])
    top = pairs[:max_num]
    rows = []
    for score, index in top:
        q, label = index // num_classes, index % num_classes
        x, y, logw, logl, z, logh, sin, cos, vx, vy = codes[q]
        box = [x, y, z, math.exp(logw), math.exp(logl), math.exp(logh), math.atan2(sin, cos), vx, vy]
        rows.append({"score": score, "label": label, "query": q, "box": box})
    if threshold is not None:  # the coder's fallback: lower the threshold until a box passes
        keep = [r["score"] > threshold for r in rows]
        t = threshold
        while not any(keep):
            t *= 0.9
            if t < 0.01:
                keep = [True] * len(rows)
                break
            keep = [r["score"] >= t for r in rows]
        rows = [r for r, k in zip(rows, keep) if k]
    if centre_range is not None:
        lo, hi = centre_range[:3], centre_range[3:]
        rows = [r for r in rows if all(lo[i] <= r["box"][i] <= hi[i] for i in range(3))]
    return rows


def _random_head_outputs(seed, batch=2, queries=40, classes=10):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(batch, queries, classes, generator=g)
    logits[:, 3] += 2.5  # query 3 is sure of every class: it must give boxes of several classes
    for sample in logits.sigmoid():  # no float32 ties, so the ranking is unique
        assert sample.flatten().unique().numel() == sample.numel()
    codes = torch.randn(batch, queries, 10, generator=g)
    codes[..., :2] *= 50.0  # centres up to ~±150 m, many outside the post-center range
    codes[..., 4] *= 8.0
    codes[:, 3, [0, 1, 4]] = torch.tensor([5.0, -5.0, 0.5])  # ... and inside the post-center range
    return logits, codes


@pytest.mark.parametrize("threshold", [None, 0.6, 0.999999])
@pytest.mark.parametrize("max_num", [300, 57])
def test_coder_equals_the_rules_written_by_hand(max_num, threshold):
    logits, codes = _random_head_outputs(seed=max_num)
    coder = NMSFreeCoder(max_num=max_num, score_threshold=threshold)
    for b, got in enumerate(coder.decode(logits, codes)):
        want = _by_hand(logits[b].tolist(), codes[b].tolist(), max_num, threshold, BEVFORMER_POST_CENTER_RANGE)
        assert 0 < len(want) < min(max_num, 400)  # the filters did drop boxes
        assert got["query_index"].tolist() == [r["query"] for r in want]
        assert got["labels"].tolist() == [r["label"] for r in want]
        assert got["scores"].tolist() == pytest.approx([r["score"] for r in want], abs=1e-6)
        torch.testing.assert_close(got["boxes"], torch.tensor([r["box"] for r in want]), atol=1e-4, rtol=1e-5)
        torch.testing.assert_close(got["box_codes"], codes[b][got["query_index"]])
        if threshold is None:
            assert got["query_index"].tolist().count(3) > 1  # one query, boxes of several classes


def test_coder_without_range_keeps_the_top_pairs_and_clips_max_num():
    logits, codes = _random_head_outputs(seed=1, queries=7, classes=3)
    got = NMSFreeCoder(max_num=500, post_center_range=None).decode(logits, codes)[0]
    assert len(got["scores"]) == 7 * 3  # every pair, max_num clipped to Q * C
    want = _by_hand(logits[0].tolist(), codes[0].tolist(), 500, None, None)
    assert got["query_index"].tolist() == [r["query"] for r in want]
    # the captioned set of predict is the same ranking, cut at K
    top = decode_detections(logits, codes, num_boxes=5)[0]
    assert top["query_index"].tolist() == got["query_index"][:5].tolist()
    assert top["labels"].tolist() == got["labels"][:5].tolist()


def test_coder_rejects_bad_settings_and_shapes():
    for kwargs, name in [({"max_num": 0}, "det_max_num"), ({"max_num": 2.5}, "det_max_num"),
                         ({"score_threshold": 1.5}, "det_score_threshold"),
                         ({"post_center_range": [0, 0, 0, 1, 1]}, "det_post_center_range"),
                         ({"post_center_range": [5, 0, 0, 1, 1, 1]}, "det_post_center_range")]:
        with pytest.raises(MTAConfigError, match=name):
            NMSFreeCoder(**kwargs)
    with pytest.raises(MTAConfigError, match="num_predictions"):
        decode_detections(torch.zeros(1, 4, 10), torch.zeros(1, 4, 10), num_boxes=0)
    with pytest.raises(ShapeError, match="bbox_preds"):
        NMSFreeCoder().decode(torch.zeros(1, 4, 10), torch.zeros(1, 5, 10))
    with pytest.raises(ShapeError, match="cls_scores"):
        NMSFreeCoder().decode(torch.zeros(4, 10), torch.zeros(4, 10))


def test_predict_returns_detections_apart_from_the_captioned_pairs(tmp_path):
    batch = make_batch(2, (2, 1), **SMALL_HW)
    model = tiny_model(batch, det_max_num=150, det_post_center_range=[-40, -40, -10, 40, 40, 10]).eval()
    assert preset("demo")["det_max_num"] == preset("paper")["det_max_num"] == 300
    assert preset("paper")["num_predictions"] == 64 and preset("demo")["det_score_threshold"] is None
    results = model.predict(batch, max_new_tokens=3)
    out = model(batch["images"], batch["intrinsics"], batch["cam2ego"])
    for b, res in enumerate(results):
        want = _by_hand(out["cls_scores"][b].tolist(), out["bbox_preds"][b].tolist(), 150, None,
                        (-40, -40, -10, 40, 40, 10))
        assert res["det_query_index"].tolist() == [r["query"] for r in want]
        assert res["det_labels"].tolist() == [r["label"] for r in want]
        assert len(res["captions"]) == len(res["boxes"]) == 5  # num_predictions of the tiny config
        top = _by_hand(out["cls_scores"][b].tolist(), out["bbox_preds"][b].tolist(), 5, None, None)
        assert res["query_index"].tolist() == [r["query"] for r in top]
    # the setting survives save / load
    again = load_reference_stack(save_reference_stack(model, tmp_path / "m"))
    assert again.detection_coder == model.detection_coder
    assert again.detection_coder.post_center_range == (-40.0, -40.0, -10.0, 40.0, 40.0, 10.0)


def test_reference_detection_scores_the_det_boxes():
    box = torch.tensor([[10.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]])
    far = box + torch.tensor([[20.0, 0, 0, 0, 0, 0, 0, 0, 0]])
    target = [{"boxes": box, "labels": torch.tensor([0])}]
    # captioned set misses the car, detections hit it: the metric must read the detections
    pred = {"boxes": far, "scores": torch.tensor([0.9]), "labels": torch.tensor([0]), "captions": ["a car ."],
            "det_boxes": box, "det_scores": torch.tensor([0.8]), "det_labels": torch.tensor([0])}
    ours, plain = ReferenceDetection(), NuScenesDetection()
    ours.update([pred], target)
    plain.update([{"boxes": box, "scores": torch.tensor([0.8]), "labels": torch.tensor([0])}], target)
    assert ours.compute()["AP/car"] == plain.compute()["AP/car"] == pytest.approx(1.0)
    with pytest.raises(DataFormatError, match=r"preds\[0\].*det_boxes"):
        ReferenceDetection().update([{k: v for k, v in pred.items() if k != "det_boxes"}], target)


@pytest.mark.parametrize("name", ["nms_free_coder", "detection_metric"])
def test_docstring_examples(name):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(f"mta_plugin.reference.{name}"))
    assert result.failed == 0 and result.attempted > 0


def test_the_lightning_module_scores_the_det_boxes(tmp_path):
    from mta_plugin.reference import build_word_tokenizer
    from mta_plugin.reference.lit import ReferenceLitModule
    from tests.reference._reference_helpers import TINY, corpus_of

    batch = make_batch(1, (2,), **SMALL_HW)
    build_word_tokenizer(corpus_of(batch), save_dir=tmp_path / "tok")
    module = ReferenceLitModule(stack={"preset": "demo", **TINY}, tokenizer=str(tmp_path / "tok"))
    metrics = module.build_metrics()
    assert type(metrics["detection"]) is ReferenceDetection
    assert module.stack.detection_coder == NMSFreeCoder()  # BEVFormer's nuScenes setting by default
