"""The fast paths of ``DenseCaptioning.update`` against plain references.

Each fast path is compared with the straightforward computation it replaces: scipy's
assignment for the no-scipy matching, an all-pairs ``hypot`` for the near-pair filter,
one group for the grouped IoU grids, caption-by-caption tokenization for the batched one,
and the per-sample checks for the batched box-value check.
"""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from mta_plugin.errors import DataFormatError
from mta_plugin.metrics._text_state import decode_texts, encode_texts
from mta_plugin.metrics.functional import box_iou_3d_pairwise
from mta_plugin.metrics.functional.tokenize import _SEPARATOR, ptb_tokenize, tokenize_all

dc = importlib.import_module("mta_plugin.metrics.functional.dense_captioning")  # not the function of that name


def _scipy_positive(iou: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = linear_sum_assignment(iou, maximize=True)
    kept = iou[rows, cols] > 0
    return rows[kept], cols[kept]


def _sparse_matrix(rng: np.random.Generator, n: int, m: int, tied: bool) -> np.ndarray:
    """At most one positive entry per row and column; equal values when ``tied``."""
    iou = np.zeros((n, m))
    k = int(rng.integers(0, min(n, m) + 1))
    rows, cols = rng.permutation(n)[:k], rng.permutation(m)[:k]
    iou[rows, cols] = 0.5 if tied else rng.uniform(0.01, 1, k)
    return iou


@pytest.mark.parametrize("tied", [False, True])
def test_no_scipy_matching_equals_scipy_on_one_positive_per_row_and_column(tied, monkeypatch):
    rng = np.random.default_rng(7)
    matrices = [_sparse_matrix(rng, int(rng.integers(1, 9)), int(rng.integers(1, 9)), tied) for _ in range(300)]
    expected = [_scipy_positive(iou) for iou in matrices]

    def no_scipy(iou):
        raise AssertionError("scipy called on a matrix with one positive per row and column")

    monkeypatch.setattr(dc, "_hungarian", no_scipy)
    for iou, (rows, cols) in zip(matrices, expected):
        got_rows, got_cols = dc._positive_matches(iou)
        np.testing.assert_array_equal(got_rows, rows)
        np.testing.assert_array_equal(got_cols, cols)


def test_matching_with_competing_predictions_is_scipys_including_ties():
    rng = np.random.default_rng(8)
    calls = []
    for trial in range(300):
        n, m = int(rng.integers(2, 9)), int(rng.integers(1, 9))
        iou = np.where(rng.random((n, m)) < 0.5, rng.uniform(0, 1, (n, m)), 0.0)
        if trial % 3 == 0:
            iou = np.round(iou * 2) / 2  # many equal values: scipy's tie-breaking decides
        if trial % 3 == 1:
            iou[1] = iou[0]  # two identical predictions
        rows, cols = dc._positive_matches(iou)
        ref_rows, ref_cols = _scipy_positive(iou)
        np.testing.assert_array_equal(rows, ref_rows)
        np.testing.assert_array_equal(cols, ref_cols)
        calls.append((iou > 0).sum(axis=0).max() > 1 or (iou > 0).sum(axis=1).max() > 1)
    assert sum(calls) > 200  # most cases really go through scipy


def _padded_scene(rng: np.random.Generator, samples: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    preds, gts = [], []
    for s in range(samples):
        m, n = int(rng.integers(0, 6)), int(rng.integers(0, 12))
        gt = np.zeros((m, 9))
        gt[:, :2] = rng.uniform(-8, 8, (m, 2))
        gt[:, 3:6] = rng.uniform(0.3, 4, (m, 3))
        gt[:, 6] = rng.uniform(-np.pi, np.pi, m)
        pred = np.zeros((n, 9))
        pred[:, :2] = rng.uniform(-8, 8, (n, 2))
        pred[:, 3:6] = rng.uniform(0.3, 4, (n, 3))
        pred[:, 6] = rng.uniform(-np.pi, np.pi, n)
        if s == 0 and m and n:  # circumcircles exactly touching: gap == r_p + r_g (3-4-5 boxes)
            gt[0, :7] = [0, 0, 0, 3, 4, 1, 0]
            pred[0, :7] = [5, 0, 0, 3, 4, 1, 0]
        preds.append(pred)
        gts.append(gt)
    return preds, gts


def test_near_pairs_equal_an_all_pairs_hypot():
    rng = np.random.default_rng(9)
    preds, gts = _padded_scene(rng, 40)
    width_p, width_g = max(len(p) for p in preds), max(len(g) for g in gts)
    got = dc._near_pairs(dc._padded(preds, width_p, dc._FAR), dc._padded(gts, width_g, -dc._FAR))
    expected = []
    for s, (p, g) in enumerate(zip(preds, gts)):
        for i in range(len(p)):
            for j in range(len(g)):
                reach = np.hypot(p[i, 3], p[i, 4]) / 2 + np.hypot(g[j, 3], g[j, 4]) / 2
                if np.hypot(p[i, 0] - g[j, 0], p[i, 1] - g[j, 1]) <= reach + 1e-6:
                    expected.append((s, i, j))
    assert list(zip(*(a.tolist() for a in got))) == expected
    assert (0, 0, 0) in expected and len(expected) > 50


def test_grouped_iou_grids_equal_one_group_and_the_pairwise_kernel(monkeypatch):
    rng = np.random.default_rng(10)
    preds, gts = _padded_scene(rng, 30)
    whole = dc._paired_iou(preds, gts)
    monkeypatch.setattr(dc, "_PAD_BUDGET", 50)  # many groups, some of one sample
    assert len(dc._sample_groups(np.array([len(p) for p in preds]), np.array([len(g) for g in gts]))) > 5
    grouped = dc._paired_iou(preds, gts)
    for p, g, a, b in zip(preds, gts, whole, grouped):
        assert a.shape == b.shape == (len(p), len(g))
        np.testing.assert_array_equal(a, b)
        if len(p) and len(g):  # every pair, near or not, from the public pairwise IoU
            rows, cols = np.divmod(np.arange(len(p) * len(g)), len(g))
            ref = box_iou_3d_pairwise(torch.from_numpy(p[rows]), torch.from_numpy(g[cols])).numpy()
            np.testing.assert_array_equal(a.ravel(), ref)


def _sample(boxes, captions):
    return {"boxes": boxes, "captions": captions}


def test_batched_value_check_names_the_first_bad_sample_and_field():
    good = torch.tensor([[0.0, 0, 0, 1, 2, 1, 0, 0, 0]])
    nan = good.clone()
    nan[0, 0] = float("nan")
    flat = good.clone()
    flat[0, 5] = 0.0
    # a bad value in sample 0 is reported before a bad caption in sample 1, as the per-sample checks do
    with pytest.raises(DataFormatError, match=r"`preds\[0\]\['boxes'\]` to be finite"):
        dc.match_dense_captions([_sample(nan, ["a"]), _sample(good, [])], [_sample(good, ["a"])] * 2)
    with pytest.raises(DataFormatError, match=r"`targets\[1\]\['boxes'\]` to be finite"):  # boxes before captions
        dc.match_dense_captions([_sample(good, ["a"]), _sample(good, [])], [_sample(good, ["a"]), _sample(nan, ["a"])])
    with pytest.raises(DataFormatError, match=r"`preds\[1\]\['captions'\]`"):  # and a later sample's values
        dc.match_dense_captions([_sample(good, ["a"]), _sample(good, []), _sample(nan, ["a"])],
                                [_sample(good, ["a"])] * 3)
    with pytest.raises(DataFormatError, match=r"`targets\[1\]\['boxes'\]` sizes w, l, h > 0, got 0.0"):
        dc.match_dense_captions([_sample(good, ["a"])] * 2, [_sample(good, ["a"]), _sample(flat, ["a"])])
    with pytest.raises(DataFormatError, match=r"`targets\[0\]` to be a dict with 'boxes'"):
        dc.match_dense_captions([_sample(good, ["a"])], [{"captions": ["a"]}])
    # lists and float32 tensors are taken as before
    items = dc.match_dense_captions([_sample(good.tolist(), ["A car."])], [_sample(good.float(), [["a car"]])])
    assert items.iou.tolist() == [1.0] and items.candidates == ["a car"] and items.references == [["a car"]]


@pytest.mark.parametrize("block", [None, 1, 3])
def test_batched_ptb_tokenization_equals_caption_by_caption(block, monkeypatch):
    from mta_plugin.metrics.functional import tokenize

    if block is not None:  # blocks of 1 and 3 captions: the separator fallback stays within its block
        monkeypatch.setattr(tokenize, "_BLOCK", block)
    lines = ["A car.", "", "  ", " , . ", "J. Smith", "It ends in b.", "no. 5 a. The", "x \x01 y", "\x01",
             "a\x00b", "two  spaces\tand\ttabs ", "line\nbreak", "(A van) isn't moving, it's 10.5 m away."]
    expected = [ptb_tokenize(line) for line in lines]
    assert tokenize_all(lines, "ptb") == expected  # holds the separator: caption by caption
    no_separator = [line for line in lines if _SEPARATOR not in line]
    assert tokenize_all(no_separator, "ptb") == [ptb_tokenize(line) for line in no_separator]
    assert tokenize_all([], "ptb") == []


def test_text_state_round_trips_and_replaces_newlines():
    texts = ["a b", "", "c\nd", "é"]
    assert decode_texts(encode_texts(texts)) == ["a b", "", "c d", "é"]
    assert decode_texts(torch.cat([encode_texts(["x"]), encode_texts([])])) == ["x"]


def test_boxes_that_require_grad_are_matched_like_detached_ones():
    boxes = torch.tensor([[0.0, 0, 0, 1, 2, 1, 0, 0, 0], [0.3, 0, 0, 1, 2, 1, 0, 0, 0]], dtype=torch.float64)
    preds = [_sample(boxes.clone().requires_grad_(True), ["a car", "a van"])]
    targets = [_sample(boxes[:1], ["a car"])]
    with_grad = dc.match_dense_captions(preds, targets)
    plain = dc.match_dense_captions([_sample(boxes, ["a car", "a van"])], targets)
    assert with_grad.iou.tolist() == plain.iou.tolist() == [1.0] and with_grad.candidates == ["a car"]


def test_samples_with_7_and_9_box_columns_are_matched_together():
    box9 = torch.tensor([[0.0, 0, 0, 1, 2, 1, 0, 0, 0]], dtype=torch.float64)
    preds = [_sample(box9[:, :7], ["a car"]), _sample(box9, ["a van"])]
    items = dc.match_dense_captions(preds, [_sample(box9, ["a car"]), _sample(box9[:, :7], ["a van"])])
    assert items.iou.tolist() == [1.0, 1.0] and items.candidates == ["a car", "a van"]
