"""Hungarian matching, matching costs and detection losses against independent computations."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from mta_plugin.boxes import encode_boxes
from mta_plugin.errors import ShapeError
from mta_plugin.reference import assign_queries, hungarian_match, sigmoid_focal_loss
from mta_plugin.reference.losses import weighted_l1_loss
from mta_plugin.reference.matching import focal_cost


def _brute_force_min(cost: torch.Tensor) -> float:
    rows, cols = cost.shape
    best = math.inf
    if rows >= cols:
        for perm in itertools.permutations(range(rows), cols):
            best = min(best, sum(float(cost[perm[c], c]) for c in range(cols)))
    else:
        for perm in itertools.permutations(range(cols), rows):
            best = min(best, sum(float(cost[r, perm[r]]) for r in range(rows)))
    return best


@pytest.mark.parametrize("shape", [(4, 4), (6, 3), (3, 5), (7, 2), (1, 1)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hungarian_matches_brute_force(shape, seed):
    cost = torch.rand(shape, generator=torch.Generator().manual_seed(seed)) * 10
    rows, cols = hungarian_match(cost)
    assert rows.dtype == torch.int64 and cols.dtype == torch.int64
    assert len(rows) == min(shape)
    assert len(set(rows.tolist())) == len(rows) and len(set(cols.tolist())) == len(cols)
    assert float(cost[rows, cols].sum()) == pytest.approx(_brute_force_min(cost), abs=1e-5)


def test_hungarian_known_answer_and_empty():
    cost = torch.tensor([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]])
    rows, cols = hungarian_match(cost)
    # Hand-checked: 0->1 (1), 1->0 (2), 2->2 (2) = 5 is the minimum of the 6 permutations.
    assert rows.tolist() == [0, 1, 2] and cols.tolist() == [1, 0, 2]
    rows, cols = hungarian_match(torch.zeros(5, 0))
    assert rows.numel() == 0 and cols.numel() == 0
    with pytest.raises(ShapeError, match="finite"):
        hungarian_match(torch.tensor([[float("nan")]]))
    with pytest.raises(ShapeError, match="2-D"):
        hungarian_match(torch.zeros(3))


def _focal_element(x: float, t: float, alpha: float = 0.25, gamma: float = 2.0) -> float:
    p = 1.0 / (1.0 + math.exp(-x))
    if t == 1.0:
        return -alpha * (1 - p) ** gamma * math.log(p)
    return -(1 - alpha) * p**gamma * math.log(1 - p)


def test_focal_loss_against_hand_computed_value():
    # One element by hand: x = 0, t = 1 → p = 0.5 → 0.25 * 0.5^2 * ln 2.
    single = sigmoid_focal_loss(torch.tensor([0.0]), torch.tensor([1.0]))
    assert single.item() == pytest.approx(0.25 * 0.25 * math.log(2.0), rel=1e-6)
    logits = torch.tensor([[0.0, 2.0, -1.0], [-3.0, 0.5, 4.0]])
    targets = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    expected = sum(
        _focal_element(float(x), float(t)) for x, t in zip(logits.flatten(), targets.flatten())
    )
    got = sigmoid_focal_loss(logits, targets, avg_factor=2.0)
    assert got.item() == pytest.approx(expected / 2.0, rel=1e-6)


def test_focal_cost_matches_mmdet_formula():
    logits = torch.tensor([[0.0, 1.0], [-2.0, 3.0]])
    labels = torch.tensor([1, 0, 1])
    cost = focal_cost(logits, labels)
    assert cost.shape == (2, 3)
    for q in range(2):
        for g, label in enumerate(labels.tolist()):
            x = float(logits[q, label])
            want = _focal_element(x, 1.0) - _focal_element(x, 0.0)
            assert float(cost[q, g]) == pytest.approx(want, rel=1e-5, abs=1e-7)


def test_weighted_l1_ignores_nan_targets():
    preds = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    targets = torch.tensor([[0.0, 2.0, float("nan")], [1.0, -1.0, 2.0]])
    weights = torch.tensor([1.0, 1.0, 0.5])
    # |1-0| + 0 + (nan ignored) + |0-1| + |0+1| + 0.5 * |0-2| = 4, / 2
    assert weighted_l1_loss(preds, targets, weights, avg_factor=2.0).item() == pytest.approx(2.0)


def test_assign_queries_picks_the_obvious_matches():
    gt = torch.tensor([[10.0, 0, 0, 2, 4, 1.5, 0, 0, 0], [-5.0, 5, 0, 1, 1, 1, 1.0, 0, 0]])
    codes = encode_boxes(gt)
    preds = torch.zeros(5, 10)
    preds[3] = codes[0]
    preds[1] = codes[1]
    preds[[0, 2, 4], 0] = 40.0
    logits = torch.full((5, 10), -4.0)
    labels = torch.tensor([0, 8])
    match = assign_queries(logits, preds, codes, labels)
    assert match.gt_index.tolist() == [0, 1]
    assert match.query_index.tolist() == [3, 1]
    empty = assign_queries(logits, preds, codes[:0], labels[:0])
    assert empty.query_index.numel() == 0
