"""DenseCaptioning: the paper's m@IoU=k and TOD3Cap's released evaluation, rebuilt from references."""

from __future__ import annotations

import random
import warnings

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from mta_plugin.errors import DataFormatError, MTAConfigError, MTAWarning
from mta_plugin.metrics import DenseCaptioning
from mta_plugin.metrics.functional import box_iou_3d_pairwise, dense_captioning, ptb_tokenize
from mta_plugin.metrics.functional.dense_captioning import match_dense_captions
from mta_plugin.metrics.functional.meteor import MeteorUnavailableError
from tests.metrics._metrics_helpers import caption, caption_scene, coco_meteor_scores, shapely_iou

pytest.importorskip("pycocoevalcap", reason="pycocoevalcap is the caption-score reference")
pytest.importorskip("shapely.geometry", reason="shapely is the IoU reference")
from benchmarks._reference import coco_caption_scores  # noqa: E402

THRESHOLDS = (0.25, 0.5)
NO_METEOR = ("bleu", "cider", "rouge")


def _dataset(seed: int, samples: int = 12):
    rng, text_rng = np.random.default_rng(seed), random.Random(seed)
    pairs = [caption_scene(rng, lambda: caption(text_rng), int(rng.integers(0, 9)), int(rng.integers(0, 12)))
             for _ in range(samples)]
    return [p for p, _ in pairs], [t for _, t in pairs]


def _paper_reference(preds, targets, meteor=None):
    """Scan2Cap-style m@IoU from shapely IoU, scipy's Hungarian and pycocoevalcap per-sample scores."""
    ious, hyps, refs = [], [], []
    for p, t in zip(preds, targets):
        iou = shapely_iou(p["boxes"], t["boxes"])
        best, cand = np.zeros(len(t["boxes"])), [""] * len(t["boxes"])
        if iou.size:
            for r, c in zip(*linear_sum_assignment(iou, maximize=True)):
                if iou[r, c] > 0:
                    best[c], cand[c] = iou[r, c], ptb_tokenize(p["captions"][r])
        ious.append(best)
        hyps += cand
        refs += [[ptb_tokenize(x) for x in rs] for rs in t["captions"]]
    iou = np.concatenate(ious)
    ref = coco_caption_scores(hyps, refs)
    per = {f"BLEU-{k + 1}": np.array(ref["bleu"][1][k]) for k in range(4)}
    per["CIDEr"], per["ROUGE-L"] = ref["cider"][1], ref["rouge"][1]
    if meteor is not None:
        per["METEOR"] = np.array(coco_meteor_scores(meteor, hyps, refs)[1])
    return {f"{name}@{k:g}": float((v * (iou >= k)).sum() / len(iou)) for k in THRESHOLDS for name, v in per.items()}


def _tod3cap_reference(preds, targets, meteor=None):
    """TOD3Cap's get_text_results.py loop, rewritten on pycocoevalcap and the devkit's scale_iou."""
    from nuscenes.eval.common.utils import scale_iou
    from nuscenes.eval.detection.data_classes import DetectionBox

    records = []
    for p, t in zip(preds, targets):
        gt_boxes = [DetectionBox(size=tuple(b[3:6].tolist())) for b in t["boxes"]]
        if not gt_boxes:
            continue
        for box, cap in zip(p["boxes"], p["captions"]):
            all_ious = [scale_iou(g, DetectionBox(size=tuple(box[3:6].tolist()))) for g in gt_boxes]
            j = all_ious.index(max(all_ious))
            records.append((max(all_ious), cap, t["captions"][j]))
    out = {}
    for k in THRESHOLDS:
        kept = [r for r in records if r[0] > k]
        hyps = [" ".join(w for w in c.split() if w not in [",", "."]) for _, c, _ in kept]
        refs = [[" ".join(w for w in r.split() if w not in [",", "."]) for r in rs] for _, _, rs in kept]
        if not kept:
            continue
        ref = coco_caption_scores(hyps, refs)
        scores = {f"BLEU-{n + 1}": ref["bleu"][0][n] for n in range(4)}
        scores.update({"CIDEr": ref["cider"][0], "ROUGE-L": ref["rouge"][0]})
        if meteor is not None:
            scores["METEOR"] = coco_meteor_scores(meteor, hyps, refs)[0]
        out.update({f"{name}@{k:g}": v * len(kept) / len(records) for name, v in scores.items()})
    return out


def _assert_close(ours, ref):
    assert set(ref) <= set(ours)
    for key, value in ref.items():
        assert ours[key] == pytest.approx(value, abs=1e-9), key


@pytest.mark.parametrize("seed", [0, 1])
def test_paper_mode_equals_the_independent_pipeline(seed):
    preds, targets = _dataset(seed)
    metric = DenseCaptioning(scorers=NO_METEOR)
    metric.update(preds[:5], targets[:5])
    metric.update(preds[5:], targets[5:])
    ours = metric.compute()
    _assert_close(ours, _paper_reference(preds, targets))
    assert ours["CIDEr@0.25"] > ours["CIDEr@0.5"] > 0


@pytest.mark.parametrize("seed", [0, 3])
def test_tod3cap_compat_equals_the_released_evaluation(seed):
    pytest.importorskip("nuscenes.eval.common.utils", reason="nuscenes-devkit gives TOD3Cap's scale_iou")
    preds, targets = _dataset(seed)
    ours = dense_captioning(preds, targets, THRESHOLDS, NO_METEOR, mode="tod3cap_compat")
    ref = _tod3cap_reference(preds, targets)
    assert len(ref) == 12  # both thresholds kept records
    _assert_close(ours, ref)


def test_meteor_in_both_modes(coco_meteor, meteor_scorer):
    pytest.importorskip("nuscenes.eval.common.utils", reason="nuscenes-devkit gives TOD3Cap's scale_iou")
    preds, targets = _dataset(4, samples=6)
    _assert_close(dense_captioning(preds, targets), _paper_reference(preds, targets, coco_meteor))
    _assert_close(dense_captioning(preds, targets, mode="tod3cap_compat"),
                  _tod3cap_reference(preds, targets, coco_meteor))


def test_hand_computed_example_one_to_one_and_thresholds():
    gt = torch.tensor([[0.0, 0, 0, 2, 4, 2, 0, 0, 0], [20.0, 0, 0, 2, 4, 2, 0, 0, 0]])
    shifted = gt[:1].clone()
    shifted[0, 0] = 2.2  # overlap 1.8 of 4 m: IoU 1.8 / 6.2 = 0.29
    preds = [{"boxes": torch.cat([shifted, shifted]), "captions": ["a red car", "a red car"]}]  # duplicate
    targets = [{"boxes": gt, "captions": [["a red car"], ["a bus"]]}]
    out = dense_captioning(preds, targets, scorers=("rouge",))
    # one of the duplicates matches GT 0 (ROUGE-L 1), GT 1 is unmatched (0): mean over 2 GT
    assert out["ROUGE-L@0.25"] == pytest.approx(0.5)
    assert out["ROUGE-L@0.5"] == 0.0
    compat = dense_captioning(preds, targets, scorers=("rouge",), mode="tod3cap_compat")
    # scale_iou ignores the shift: both duplicates hit GT 0 with IoU 1, normalised by 2 predictions
    assert compat["ROUGE-L@0.5"] == pytest.approx(1.0)


def test_empty_predictions_and_samples_without_ground_truth():
    preds, targets = _dataset(5, samples=4)
    empty = [{"boxes": torch.zeros(0, 9), "captions": []} for _ in preds]
    out = dense_captioning(empty, targets, scorers=NO_METEOR)
    assert all(v == 0.0 for v in out.values()) and len(out) == 12
    far = torch.tensor([[90.0, 90, 0, 1, 1, 1, 0, 0, 0]])  # boxes in every sample, none overlapping
    far_preds = [{"boxes": far, "captions": ["a car"]} for _ in preds]
    assert all(v == 0.0 for v in dense_captioning(far_preds, targets, scorers=NO_METEOR).values())
    no_gt = [{"boxes": torch.zeros(0, 9), "captions": []} for _ in preds]
    assert all(v == 0.0 for v in dense_captioning(preds, no_gt, scorers=NO_METEOR).values())
    assert all(v == 0.0 for v in dense_captioning(preds, no_gt, scorers=NO_METEOR, mode="tod3cap_compat").values())


def test_missing_java_warns_or_raises(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("JAVA_HOME", raising=False)
    with pytest.warns(MTAWarning, match="METEOR is skipped"):
        metric = DenseCaptioning()
    preds, targets = _dataset(6, samples=2)
    metric.update(preds, targets)
    assert "METEOR@0.5" not in metric.compute() and "CIDEr@0.5" in metric.compute()
    with pytest.raises(MeteorUnavailableError, match="leave 'meteor' out"):
        DenseCaptioning(on_missing_meteor="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DenseCaptioning(scorers=NO_METEOR)  # no METEOR asked: no warning


def test_bad_options_and_inputs_are_named():
    with pytest.raises(MTAConfigError, match="`mode`"):
        DenseCaptioning(mode="scan2cap")
    with pytest.raises(MTAConfigError, match="`scorers`"):
        DenseCaptioning(scorers=("spice",))
    with pytest.raises(MTAConfigError, match="`iou_thresholds`"):
        DenseCaptioning(iou_thresholds=(1.5,))
    box = torch.zeros(1, 9) + 1
    with pytest.raises(DataFormatError, match=r"preds\[0\]\['captions'\]"):
        dense_captioning([{"boxes": box, "captions": []}], [{"boxes": box, "captions": ["a"]}], scorers=("bleu",))
    with pytest.raises(DataFormatError, match=r"targets\[0\]"):
        dense_captioning([{"boxes": box, "captions": ["a"]}], [{"boxes": box}], scorers=("bleu",))


def test_paper_mode_pairs_one_to_one_maximising_summed_iou_worked_example():
    """The module docstring's example: GT A loses its best prediction p to GT B."""
    def box(x: float) -> list[float]:
        return [x, 0.0, 0.0, 1.0, 2.0, 1.0, 0.0, 0.0, 0.0]  # 2 m along the heading, 1 m wide and high

    preds = [{"boxes": torch.tensor([box(0.2), box(-0.4)], dtype=torch.float64),
              "captions": ["caption of p", "caption of q"]}]
    targets = [{"boxes": torch.tensor([box(0.0), box(1.2)], dtype=torch.float64),
                "captions": ["reference of a", "reference of b"]}]
    items = match_dense_captions(preds, targets, "paper")
    np.testing.assert_allclose(items.iou, [2 / 3, 1 / 3], atol=1e-12)  # (2 - d) / (2 + d), d = 0.4 and 1.0
    assert items.candidates == ["caption of q", "caption of p"]  # A gets q although p is its best
    # p would be A's best prediction: 9/11 against q's 2/3
    iou_p_a = float(box_iou_3d_pairwise(preds[0]["boxes"][:1], targets[0]["boxes"][:1]))
    assert iou_p_a == pytest.approx(9 / 11, abs=1e-12)
    # B counts at 0.25 with p's caption and not at 0.5
    out = dense_captioning(
        [{"boxes": preds[0]["boxes"], "captions": ["a red car", "a blue van"]}],
        [{"boxes": targets[0]["boxes"], "captions": ["a red car", "a grey truck"]}],
        iou_thresholds=(0.25, 0.5), scorers=("rouge",))
    # A is scored with q's "a blue van" against "a red car" (LCS 1 of 3 words: ROUGE-L 1/3), not with
    # p's identical caption (1.0); B with p's "a red car" against "a grey truck" (1/3), only at 0.25
    assert out["ROUGE-L@0.25"] == pytest.approx((1 / 3 + 1 / 3) / 2, abs=1e-12)
    assert out["ROUGE-L@0.5"] == pytest.approx((1 / 3) / 2, abs=1e-12)
