"""Captions from GT boxes and the teacher-forced NLL: each value checked against a computation of its own.

* the NLL against ``F.cross_entropy`` over logits of one unpadded caption at a time, aligned by hand;
* the scores against pycocoevalcap's ``Bleu`` / ``Cider`` / ``Rouge`` on the PTB-tokenized captions;
* objects without a caption skipped, the per-sample cap, and the switch that leaves the metrics out.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch
import torch.nn.functional as F

from mta_plugin.boxes import encode_boxes
from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.metrics import GTBoxCaptioning
from mta_plugin.metrics.functional import ptb_tokenize
from tests.reference._reference_helpers import SMALL_HW, TINY, corpus_of, make_batch, tiny_model

pytest.importorskip("pycocoevalcap", reason="pycocoevalcap is the caption-score reference")
from benchmarks._reference import coco_caption_scores  # noqa: E402

SCORE_KEYS = ("GT-CIDEr", "GT-BLEU-4", "GT-ROUGE-L")


@pytest.fixture(scope="module")
def batch() -> dict:
    b = make_batch(3, (4, 3, 2), seed=3, **SMALL_HW)
    b["gt_captions"][0][1] = ""  # objects without a caption: skipped
    b["gt_captions"][1][2] = "   "
    b["gt_captions"][2] = ["", ""]  # a sample with none
    b["gt_num_pts"] = [torch.ones(len(x), dtype=torch.long) for x in b["gt_boxes"]]
    return b


@pytest.fixture(scope="module")
def stack(batch):
    return tiny_model(batch).eval()


def _nll_by_hand(stack, batch, b: int, g: int) -> tuple[float, int]:
    """Summed cross-entropy of GT caption ``g`` of sample ``b``, one unpadded row, positions aligned here."""
    tok = stack.tokenizer
    ids = tok(batch["gt_captions"][b][g], add_special_tokens=False)["input_ids"][: stack.max_caption_tokens]
    seq = torch.tensor([[tok.bos_token_id, *ids, tok.eos_token_id]])
    bev = stack.bev_map(stack(batch["images"], batch["intrinsics"], batch["cam2ego"])["bev_embed"])
    code = encode_boxes(batch["gt_boxes"][b][g])[None]
    logits = stack.caption_head(bev, code, torch.tensor([b]), seq, torch.ones_like(seq)).logits[0]
    prefix = stack.caption_head.num_visual_tokens
    # the logits at prefix + t predict text token t + 1: <s> predicts the first word, the last word </s>
    ce = F.cross_entropy(logits[prefix: prefix + seq.shape[1] - 1], seq[0, 1:], reduction="sum")
    return float(ce), seq.shape[1] - 1


@torch.no_grad()
def test_nll_equals_cross_entropy_by_hand_and_uncaptioned_objects_are_skipped(stack, batch):
    found = stack.caption_gt_boxes(batch, max_new_tokens=4)
    expected = [(b, g) for b, caps in enumerate(batch["gt_captions"]) for g, c in enumerate(caps) if c.strip()]
    assert list(zip(found.sample_index.tolist(), found.gt_index.tolist())) == expected == [
        (0, 0), (0, 2), (0, 3), (1, 0), (1, 1)]
    assert found.references == [batch["gt_captions"][b][g] for b, g in expected]
    assert len(found.captions) == len(expected)
    by_hand = [_nll_by_hand(stack, batch, b, g) for b, g in expected]
    torch.testing.assert_close(found.nll, torch.tensor([v for v, _ in by_hand], dtype=torch.float64),
                               rtol=1e-5, atol=1e-4)
    assert found.num_tokens.tolist() == [n for _, n in by_hand]
    # the metric's GT-NLL is per token over the whole set (not a mean of per-object means)
    metric = GTBoxCaptioning(scorers=("rouge",))
    preds = stack.predict(batch, max_new_tokens=4, gt_box_captions=True)
    metric.update(preds, [{"captions": c} for c in batch["gt_captions"]])
    out = {k: float(v) for k, v in metric.compute().items()}
    mean = sum(v for v, _ in by_hand) / sum(n for _, n in by_hand)
    assert out["GT-NLL"] == pytest.approx(mean, rel=1e-5)
    assert out["GT-PPL"] == pytest.approx(math.exp(mean), rel=1e-5)
    assert out["GT-objects"] == 5


@torch.no_grad()
def test_predict_attaches_the_same_rows_and_caps_them_per_sample(stack, batch):
    alone = stack.caption_gt_boxes(batch, max_objects=2, max_new_tokens=4)
    assert list(zip(alone.sample_index.tolist(), alone.gt_index.tolist())) == [(0, 0), (0, 2), (1, 0), (1, 1)]
    preds = stack.predict(batch, max_new_tokens=4, gt_box_captions=True, gt_box_max_objects=2)
    assert [p["gt_box_index"].tolist() for p in preds] == [[0, 2], [0, 1], []]
    assert sum((p["gt_box_captions"] for p in preds), []) == alone.captions  # the same BEV, the same rows
    torch.testing.assert_close(torch.cat([p["gt_box_nll"] for p in preds]), alone.nll)
    assert "gt_box_index" not in stack.predict(batch, max_new_tokens=4)[0]
    # with sampling, the GT-box pass leaves the RNG as it found it: the next batch's captions do not move
    following = []
    for gt_box in (False, True):
        torch.manual_seed(1)
        stack.predict(batch, max_new_tokens=4, top_p=0.9, gt_box_captions=gt_box)
        following.append([p["captions"] for p in stack.predict(batch, max_new_tokens=4, top_p=0.9)])
    assert following[0] == following[1]
    with pytest.raises(MTAConfigError, match="max_objects"):
        stack.caption_gt_boxes(batch, max_objects=0)


def test_scores_equal_pycocoevalcap_on_the_tokenized_captions(stack, batch):
    refs = [[c for c in caps] for caps in batch["gt_captions"]]
    with torch.no_grad():
        model_preds = stack.predict(batch, max_new_tokens=6, gt_box_captions=True)
    # and captions that share n-grams with their references, so BLEU-4 is not 0 (and one with two references)
    made = [{"gt_box_index": torch.tensor([0, 1, 2]), "gt_box_captions": [
                "A red car is parked 5.0 meters away on the left.", "a truck, moving", "a blue bus is waiting"],
             "gt_box_nll": torch.zeros(3), "gt_box_tokens": torch.ones(3, dtype=torch.long)}]
    made_refs = [{"captions": ["a red car is parked 4.0 meters away on the left .", "a white truck is moving",
                               ["a blue bus is waiting on the right", "a bus waits"]]}]
    metric = GTBoxCaptioning()
    metric.update(model_preds, [{"captions": c} for c in refs])
    metric.update(made, made_refs)
    got = {k: float(v) for k, v in metric.compute().items()}

    hyps, gts = [], []
    for pred, caps in zip(model_preds + made, refs + [made_refs[0]["captions"]]):
        for text, g in zip(pred["gt_box_captions"], pred["gt_box_index"].tolist()):
            hyps.append(ptb_tokenize(text))
            gts.append([ptb_tokenize(r) for r in ([caps[g]] if isinstance(caps[g], str) else caps[g])])
    ref = coco_caption_scores(hyps, gts)
    assert got["GT-objects"] == len(hyps) == 8
    assert got["GT-BLEU-4"] == pytest.approx(ref["bleu"][0][3], abs=1e-9)
    assert got["GT-CIDEr"] == pytest.approx(ref["cider"][0], abs=1e-9)
    assert got["GT-ROUGE-L"] == pytest.approx(ref["rouge"][0], abs=1e-9)
    assert got["GT-BLEU-4"] > 0.01 and got["GT-CIDEr"] > 0.1


def test_metric_without_objects_and_with_bad_fields():
    metric = GTBoxCaptioning()
    empty = {"gt_box_index": torch.zeros(0, dtype=torch.long), "gt_box_captions": [], "gt_box_nll": torch.zeros(0),
             "gt_box_tokens": torch.zeros(0, dtype=torch.long)}
    metric.update([empty], [{"captions": []}])
    out = metric.compute()
    assert float(out["GT-objects"]) == 0 and all(math.isnan(float(out[k])) for k in (*SCORE_KEYS, "GT-NLL"))
    with pytest.raises(DataFormatError, match="gt_box_captions=True"):
        metric.update([{"boxes": torch.zeros(0, 9)}], [{"captions": []}])
    with pytest.raises(DataFormatError, match="captions"):
        metric.update([{**empty, "gt_box_index": torch.tensor([3]), "gt_box_captions": ["a"],
                        "gt_box_nll": torch.zeros(1), "gt_box_tokens": torch.ones(1)}], [{"captions": ["x"]}])


@pytest.mark.parametrize("enabled", [True, False])
def test_evaluate_module_reports_them_only_when_enabled(batch, enabled):
    from mta_plugin.reference.evaluation import evaluate_module
    from mta_plugin.reference.lit import ReferenceLitModule

    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a tokenizer from `caption_corpus` is not saved: fine here
        module = ReferenceLitModule(stack={"preset": "demo", **TINY}, caption_corpus=corpus_of(batch),
                                    generation={"max_new_tokens": 4},
                                    metrics={"detection": False, "gt_box_captions": enabled,
                                             "gt_box_max_objects": 1})
    metrics = evaluate_module(module, [batch], keep_samples=0, progress=False).metrics
    assert "CIDEr@0.5" in metrics
    gt_keys = {k for k in metrics if k.startswith("GT-")}
    if enabled:
        assert gt_keys == {*SCORE_KEYS, "GT-NLL", "GT-PPL", "GT-objects"}
        assert metrics["GT-objects"] == 2  # one per sample with a caption (the cap), none from sample 2
        assert math.isfinite(metrics["GT-NLL"]) and metrics["GT-NLL"] > 0
    else:
        assert not gt_keys


def test_the_metric_doctest_runs():
    import doctest

    from mta_plugin.metrics import gt_box_captioning

    result = doctest.testmod(gt_box_captioning)
    assert result.failed == 0 and result.attempted > 0
