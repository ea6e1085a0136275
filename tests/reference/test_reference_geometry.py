"""Camera projection and the BEV lift against hand-computed pixel positions."""

from __future__ import annotations

import pytest
import torch

from mta_plugin.reference import LiftBEVEncoder, bev_pillar_points, project_to_cameras
from mta_plugin.reference.decoder import inverse_sigmoid
from tests.reference._reference_helpers import camera_rig

H, W, F = 90, 160, 100.0


def _front_camera(translation=(0.0, 0.0, 0.0)):
    intrinsics = torch.tensor([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]]).view(1, 1, 3, 3)
    pose = torch.eye(4)
    # camera x (right) = ego -y, camera y (down) = ego -z, camera z (forward) = ego +x
    pose[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pose[:3, 3] = torch.tensor(translation)
    return intrinsics, pose.view(1, 1, 4, 4)


def _grid(u: float, v: float) -> tuple[float, float]:
    return (u + 0.5) / W * 2 - 1, (v + 0.5) / H * 2 - 1


def test_projection_hand_computed():
    intrinsics, cam2ego = _front_camera()
    points = torch.tensor([[10.0, 0.0, 0.0], [10.0, 2.0, 1.0], [-10.0, 0.0, 0.0], [1.0, 5.0, 0.0]])
    grid, valid = project_to_cameras(points, intrinsics, cam2ego, (H, W))
    assert grid.shape == (1, 1, 4, 2) and valid.shape == (1, 1, 4)
    # (10, 0, 0): straight ahead → principal point (80, 45).
    assert grid[0, 0, 0].tolist() == pytest.approx(_grid(80.0, 45.0), abs=1e-6)
    # (10, 2, 1): camera (x, y, z) = (-2, -1, 10) → u = 80 - 20, v = 45 - 10.
    assert grid[0, 0, 1].tolist() == pytest.approx(_grid(60.0, 35.0), abs=1e-6)
    # behind the camera, and far outside the image (u = 80 - 500).
    assert valid[0, 0].tolist() == [True, True, False, False]


def test_projection_uses_camera_translation():
    intrinsics, cam2ego = _front_camera(translation=(1.0, 0.0, 1.6))
    grid, valid = project_to_cameras(torch.tensor([[11.0, 0.0, 1.6]]), intrinsics, cam2ego, (H, W))
    assert bool(valid.all())
    assert grid[0, 0, 0].tolist() == pytest.approx(_grid(80.0, 45.0), abs=1e-6)


def test_pillar_points_layout():
    pts = bev_pillar_points(2, 4, (-4.0, -2.0, -1.0, 4.0, 2.0, 3.0), 2)
    assert pts.shape == (2, 8, 3)
    # row i runs along y, column j along x, flattened i * bev_w + j; heights are cell centres.
    assert pts[0, 0].tolist() == [-3.0, -1.0, 0.0]
    assert pts[1, 5].tolist() == [-1.0, 1.0, 2.0]


def test_lift_averages_the_cameras_that_see_a_cell():
    intrinsics, cam2ego = camera_rig(H, W)
    encoder = LiftBEVEncoder(4, 20, 20, (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0))
    # camera c's feature map is the constant c + 1
    feats = (torch.arange(6, dtype=torch.float32) + 1).view(1, 6, 1, 1, 1).expand(1, 6, 4, 12, 20)
    lifted = encoder.lift(feats, intrinsics[None], cam2ego[None], (H, W))
    # 4 heights x 4 channels, heights folded into channels (lowest first)
    assert lifted.shape == (1, 16, 20, 20)
    # cell (row 10, col 15) = (x 28.2, y 2.6): only the front camera (index 0) sees it
    assert lifted[0, :, 10, 15].tolist() == pytest.approx([1.0] * 16, abs=1e-5)
    # cell (row 10, col 4) = (x -28.2, y 2.6): only the back camera (index 3) sees it
    assert lifted[0, :, 10, 4].tolist() == pytest.approx([4.0] * 16, abs=1e-5)


def test_lift_keeps_the_heights_apart():
    """Each height of a pillar samples its own image row: the depth cue of the lift."""
    intrinsics, cam2ego = _front_camera(translation=(0.0, 0.0, 1.5))
    pc_range = (0.0, -1.0, -2.0, 20.0, 1.0, 2.0)  # one row of 10 cells along x, 2 m each
    encoder = LiftBEVEncoder(1, 1, 10, pc_range, num_points_in_pillar=2)  # heights z = -1, +1
    # feature = image row v (pixel centres), on a full-resolution map
    rows = torch.arange(H, dtype=torch.float32).view(1, 1, 1, H, 1).expand(1, 1, 1, H, W)
    lifted = encoder.lift(rows, intrinsics, cam2ego, (H, W))
    assert lifted.shape == (1, 2, 1, 10)
    for j in range(10):
        x = 1.0 + 2.0 * j  # cell centre
        for z_index, z in enumerate((-1.0, 1.0)):
            v = H / 2 + F * (1.5 - z) / x  # pinhole: v = cy + f * (down) / depth
            if 0 <= v <= H - 1:
                assert lifted[0, z_index, 0, j].item() == pytest.approx(v, abs=1e-3), (j, z)
            elif v > H:
                assert lifted[0, z_index, 0, j].item() == 0.0  # below the image: no camera sees it


def test_inverse_sigmoid_inverts_sigmoid():
    x = torch.linspace(-5, 5, 11)
    assert torch.allclose(inverse_sigmoid(x.sigmoid()), x, atol=1e-4)
