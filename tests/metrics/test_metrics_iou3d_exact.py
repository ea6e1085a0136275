"""Rotated 3D IoU against exact rational arithmetic on the same float64 inputs.

Tolerance: ``max(1e-12, 1e-9 * exact)``. Cases: random pairs, near-touching pairs of
5 mm to 50 m boxes placed 0-500 m from the origin, yaw near ±pi, and the three failures
the issue reports.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mta_plugin.metrics.functional import box_iou_3d, box_iou_3d_pairwise
from tests.metrics._exact_iou import exact_iou


def _assert_exact(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    ours = box_iou_3d_pairwise(a, b).numpy()
    assert ((ours >= 0) & (ours <= 1)).all()
    exact = np.array([float(exact_iou(a[k].tolist(), b[k].tolist())) for k in range(len(a))])
    tol = np.maximum(1e-12, 1e-9 * exact)
    bad = np.flatnonzero(np.abs(ours - exact) > tol)
    assert len(bad) == 0, [(int(k), ours[k], exact[k], a[k].tolist(), b[k].tolist()) for k in bad[:3]]
    return exact


def _boxes(rng: np.random.Generator, n: int, size: np.ndarray, origin: np.ndarray) -> np.ndarray:
    out = np.zeros((n, 9))
    out[:, :2] = origin
    out[:, 2] = rng.uniform(-1, 1, n) * size
    out[:, 3:6] = size[:, None] * rng.uniform(0.3, 1.0, (n, 3))
    out[:, 6] = rng.uniform(-math.pi, math.pi, n)
    return out


def test_random_pairs_equal_exact_arithmetic():
    rng = np.random.default_rng(0)
    n = 300
    a = _boxes(rng, n, np.full(n, 3.0), rng.uniform(-5, 5, (n, 2)))
    b = _boxes(rng, n, np.full(n, 3.0), a[:, :2] + rng.normal(0, 1.5, (n, 2)))
    exact = _assert_exact(torch.from_numpy(a), torch.from_numpy(b))
    assert (exact > 0).sum() > 100 and (exact == 0).sum() > 10  # both kinds really occur


def _near_touching(rng: np.random.Generator, n: int, relative_yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box b beside box a (along its length or width), overlapping or apart by a tiny amount."""
    size = 10 ** rng.uniform(math.log10(5e-3), math.log10(50), n)
    distance = rng.uniform(0, 500, n)
    angle = rng.uniform(-math.pi, math.pi, n)
    a = _boxes(rng, n, size, np.stack([distance * np.cos(angle), distance * np.sin(angle)], 1))
    b = a.copy()
    b[:, 3:6] *= rng.uniform(0.5, 1.5, (n, 3))
    b[:, 6] = a[:, 6] + relative_yaw
    gap = size * rng.choice([1e-3, 1e-5, 1e-7, 1e-9, 0.0, -1e-9, -1e-7, -1e-5, -1e-3], n)
    along = rng.random(n) < 0.5  # beside the length (end to end) or the width (side by side)
    half_a = np.where(along, a[:, 4], a[:, 3]) / 2
    half_b = np.where(along, b[:, 4], b[:, 3]) / 2
    shift = half_a + half_b + gap
    direction = a[:, 6] + np.where(along, 0.0, math.pi / 2)
    lateral = rng.uniform(-0.3, 0.3, n) * size  # slide along the touching side
    b[:, 0] = a[:, 0] + shift * np.cos(direction) - lateral * np.sin(direction)
    b[:, 1] = a[:, 1] + shift * np.sin(direction) + lateral * np.cos(direction)
    return a, b


@pytest.mark.parametrize("yaw_kind", ["parallel", "tiny", "turned"])
def test_near_touching_pairs_5mm_to_50m_up_to_500m_away(yaw_kind):
    rng = np.random.default_rng({"parallel": 1, "tiny": 2, "turned": 3}[yaw_kind])
    n = 250
    relative = {"parallel": np.zeros(n), "tiny": rng.choice([1e-12, -1e-9, 1e-7], n),
                "turned": rng.choice([0.0, math.pi / 2, math.pi, -math.pi / 2], n) + rng.normal(0, 1e-10, n)}
    a, b = _near_touching(rng, n, relative[yaw_kind])
    exact = _assert_exact(torch.from_numpy(a), torch.from_numpy(b))
    assert (exact > 0).sum() > 20 and (exact == 0).sum() > 20


def test_yaw_near_plus_minus_pi():
    rng = np.random.default_rng(4)
    n = 120
    a = _boxes(rng, n, np.full(n, 4.0), rng.uniform(-500, 500, (n, 2)))
    eps = rng.choice([0.0, 1e-15, 1e-12, 1e-9, 1e-6], n)
    a[:, 6] = math.pi - eps
    b = a.copy()
    b[:, 6] = -(math.pi - eps[::-1])
    b[n // 2:, :2] += rng.normal(0, 0.5, (n - n // 2, 2))  # half identical, half shifted
    b[n // 2:, 6] = rng.choice([-1.0, 1.0], n - n // 2) * (math.pi - eps[n // 2:])
    _assert_exact(torch.from_numpy(a), torch.from_numpy(b))


def _t(box: list[float]) -> torch.Tensor:
    return torch.tensor([box], dtype=torch.float64)  # not float32 first: the same float64 inputs


def test_the_three_failures_of_issue_11():
    cube = [500.0, 0.0, 0.0, 0.01, 0.01, 0.01, 0.3]
    b = list(cube)
    shift = 0.01 - 1e-5  # across the side: overlap 1e-5 m of 1 cm
    b[0] += shift * -math.sin(0.3)
    b[1] += shift * math.cos(0.3)
    iou = float(box_iou_3d(_t(cube), _t(b)))
    exact = float(exact_iou(cube, b))
    assert exact == pytest.approx(5.0e-4, rel=1e-3)
    assert iou == pytest.approx(exact, rel=1e-9)

    c = [50.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]
    d = [52.000001, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]  # 1e-6 m apart
    assert float(exact_iou(c, d)) == 0.0
    assert float(box_iou_3d(_t(c), _t(d))) == 0.0

    e = [3.0, -2.0, 0.0, 2.0, 4.0, 1.5, math.pi - 1e-12]
    f = [*e[:6], -(math.pi - 1e-12)]
    iou = float(box_iou_3d_pairwise(_t(e), _t(f)))
    assert iou <= 1.0 and iou == pytest.approx(float(exact_iou(e, f)), abs=1e-12)
