"""The reference stack under fp16 autocast (``16-mixed``): what BEVFormer computes in fp32 (``force_fp32``) is.

Both found by the GPU check's CPU path (``benchmarks/gpu_check.py --device cpu --tiny``):

* the Hungarian assignment's cost: in fp16 the focal cost's ``eps`` (1e-12) is 0 and a saturated sigmoid is
  exactly 0 or 1, so ``log`` gave -inf and the matcher refused the cost;
* the camera projection of the BEV lift: the pixel coordinates of points near or behind a camera overflowed
  fp16 (inf), and ``grid_sample`` made NaN features of them.
"""

from __future__ import annotations

import torch

from mta_plugin.boxes import encode_boxes
from mta_plugin.reference import assign_queries, project_to_cameras


def test_fp16_outputs_with_saturated_scores_are_matched_as_their_fp32_values() -> None:
    gt = torch.tensor([[10.0, 0, 0, 2, 4, 1.5, 0, 0, 0], [-5.0, 5, 0, 1, 1, 1, 1.0, 0, 0]])
    codes = encode_boxes(gt)
    g = torch.Generator().manual_seed(0)
    preds = (codes[torch.tensor([0, 1, 0, 1, 0, 1])] + torch.randn(6, 10, generator=g)).half()
    logits = (torch.randn(6, 10, generator=g) * 12).half()  # |x| up to ~30: sigmoid is 0 or 1 in fp16
    logits[0, 0], logits[3, 8] = -30.0, 30.0
    labels = torch.tensor([0, 8])
    assert (torch.sigmoid(logits) == 0).any() and (torch.sigmoid(logits) == 1).any()
    with torch.autocast("cpu", dtype=torch.float16):  # as in a `16-mixed` training step
        got = assign_queries(logits, preds, codes.half(), labels)
    want = assign_queries(logits.float(), preds.float(), codes.half().float(), labels)
    assert got.query_index.tolist() == want.query_index.tolist()
    assert got.gt_index.tolist() == want.gt_index.tolist() == [0, 1]


def test_camera_projection_under_fp16_autocast_is_the_fp32_projection() -> None:
    points = torch.tensor([[20.0, 0.0, 1.0], [0.05, 0.0, 1.5], [-30.0, 2.0, 0.0], [51.2, 51.2, 3.0]])
    intrinsics = torch.tensor([[800.0, 0, 400], [0, 800.0, 240], [0, 0, 1]]).expand(1, 2, 3, 3)
    cam2ego = torch.eye(4).expand(1, 2, 4, 4).clone()
    cam2ego[:, :, :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # looking along +x
    cam2ego[:, 1, :3, 3] = torch.tensor([0.0, 0, 1.5])
    want_grid, want_valid = project_to_cameras(points, intrinsics, cam2ego, (480, 800))
    with torch.autocast("cpu", dtype=torch.float16):
        grid, valid = project_to_cameras(points.half(), intrinsics.half(), cam2ego.half(), (480, 800))
    assert grid.dtype == torch.float32 and torch.isfinite(grid).all()
    assert torch.equal(valid, want_valid) and want_valid.any() and not want_valid.all()
    torch.testing.assert_close(grid, want_grid, rtol=2e-3, atol=2e-3)  # the inputs were rounded to fp16
