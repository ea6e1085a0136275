"""Rotated 3D IoU against shapely; scale_iou against nuscenes-devkit and by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mta_plugin.errors import ShapeError
from mta_plugin.metrics.functional import box_iou_3d, box_iou_3d_pairwise, scale_iou
from mta_plugin.metrics.functional.iou3d import bev_corners
from tests.metrics._metrics_helpers import shapely_iou

pytest.importorskip("shapely.geometry", reason="shapely is the polygon reference")


def _random_boxes(gen: torch.Generator, n: int, spread: float = 4.0) -> torch.Tensor:
    b = torch.zeros(n, 9, dtype=torch.float64)
    b[:, :2] = (torch.rand(n, 2, generator=gen) * 2 - 1) * spread
    b[:, 2] = torch.rand(n, generator=gen)
    b[:, 3:6] = torch.rand(n, 3, generator=gen) * 3 + 0.2
    b[:, 6] = (torch.rand(n, generator=gen) * 2 - 1) * math.pi
    return b


def test_rotated_iou_matches_shapely_including_edge_cases():
    gen = torch.Generator().manual_seed(0)
    a, b = _random_boxes(gen, 40), _random_boxes(gen, 36)
    b[:4] = a[:4]                                  # identical boxes
    b[4:8] = a[4:8]
    b[4:8, 6] += math.pi                           # same box, heading flipped
    a[8, 6], b[8] = math.pi - 1e-9, a[8].clone()   # yaw near +pi against near -pi
    b[8, 6] = -math.pi + 1e-9
    b[9] = a[9]
    b[9, 3:6] *= 0.5                               # contained
    b[10] = a[10]
    b[10, 0] += a[10, 4] * math.cos(a[10, 6])      # touching end to end
    b[10, 1] += a[10, 4] * math.sin(a[10, 6])
    expected = shapely_iou(a, b)
    np.testing.assert_allclose(box_iou_3d(a, b).numpy(), expected, atol=1e-9)
    assert (expected > 0).sum() > 100  # the random draw really overlaps a lot
    np.testing.assert_allclose(box_iou_3d_pairwise(a[:36], b).numpy(), np.diag(expected[:36]), atol=1e-9)


def test_rotated_iou_hand_values_and_dtypes():
    a = torch.tensor([[0.0, 0, 0, 2, 4, 2, 0]])
    b = torch.tensor([[1.0, 0, 0, 2, 4, 2, 0], [0.0, 0, 0, 2, 4, 2, math.pi / 2], [0.0, 0, 1.0, 2, 4, 2, 0],
                      [0.0, 0, 5.0, 2, 4, 2, 0], [10.0, 0, 0, 2, 4, 2, 0]])
    # shift 1 m along l: 3/5; crossed: 2x2 of 8 -> 4/12; half height: 8/24; no z or BEV overlap: 0
    np.testing.assert_allclose(box_iou_3d(a, b).numpy(), [[0.6, 1 / 3, 1 / 3, 0.0, 0.0]], atol=1e-12)
    assert box_iou_3d(a, b).dtype == torch.float32
    assert box_iou_3d(a.double(), b.double()).dtype == torch.float64
    assert box_iou_3d(a, b[:0]).shape == (1, 0)


def test_bev_corners_are_counter_clockwise_with_length_along_heading():
    corners = bev_corners(torch.tensor([[1.0, 2.0, 0, 2.0, 4.0, 1.0, math.pi / 2]], dtype=torch.float64))[0]
    np.testing.assert_allclose(corners.numpy(), [[2, 4], [0, 4], [0, 0], [2, 0]], atol=1e-12)


def test_scale_iou_matches_the_devkit_and_ignores_position():
    utils = pytest.importorskip("nuscenes.eval.common.utils", reason="nuscenes-devkit is the scale_iou reference")
    from nuscenes.eval.detection.data_classes import DetectionBox

    gen = torch.Generator().manual_seed(1)
    a, b = _random_boxes(gen, 12, spread=50), _random_boxes(gen, 9, spread=50)
    ours = scale_iou(a, b).numpy()
    for i in range(12):
        for j in range(9):
            box_a = DetectionBox(size=tuple(a[i, 3:6].tolist()))
            ref = utils.scale_iou(box_a, DetectionBox(size=tuple(b[j, 3:6].tolist())))
            assert ours[i, j] == pytest.approx(ref, abs=1e-12)
    assert float(scale_iou(torch.tensor([[0.0, 0, 0, 1, 2, 1]]), torch.tensor([[9.0, 9, 9, 1, 1, 1]]))) == 0.5


def test_bad_shapes_are_named():
    with pytest.raises(ShapeError, match="`boxes1`"):
        box_iou_3d(torch.zeros(3, 5), torch.zeros(2, 9))
    with pytest.raises(ShapeError, match="`boxes2`"):
        scale_iou(torch.zeros(3, 9), torch.zeros(2))
    with pytest.raises(ShapeError, match="pair up"):
        box_iou_3d_pairwise(torch.zeros(3, 9), torch.zeros(2, 9))
