"""3D IoU of nuScenes boxes: rotated (yaw about z) and nuScenes' size-only ``scale_iou``.

Boxes are decoded ``(x, y, z, w, l, h, yaw, ...)`` with ``(x, y, z)`` the centre, ``l``
along the heading and ``w`` across it (see :mod:`mta_plugin.boxes`). The rotated IoU is
``area(BEV_a ∩ BEV_b) * overlap_z / (vol_a + vol_b - that)``; the BEV intersection of two
rectangles is the convex polygon spanned by the corners of each inside the other and
the crossings of their edges, ordered by angle around its centroid and measured with
the shoelace formula, all batched in torch (float64 inside).
"""

from __future__ import annotations

import torch

from mta_plugin.errors import ShapeError

_EPS = 1e-9


def _check_boxes(name: str, boxes: torch.Tensor) -> None:
    if not isinstance(boxes, torch.Tensor) or boxes.ndim != 2 or boxes.shape[-1] < 7:
        shape = tuple(boxes.shape) if isinstance(boxes, torch.Tensor) else type(boxes).__name__
        raise ShapeError(f"Expected `{name}` to be a tensor [N, >=7] of decoded boxes, got {shape}")


def bev_corners(boxes: torch.Tensor) -> torch.Tensor:
    """Counter-clockwise BEV corners ``[..., 4, 2]`` of decoded boxes ``[..., >=7]``.

    Example:
        >>> bev_corners(torch.tensor([[0.0, 0, 0, 2, 4, 1, 0]]))[0]
        tensor([[ 2., -1.],
                [ 2.,  1.],
                [-2.,  1.],
                [-2., -1.]])
    """
    half_l, half_w, yaw = boxes[..., 4] / 2, boxes[..., 3] / 2, boxes[..., 6]
    local = torch.stack(
        [torch.stack([half_l, -half_w], -1), torch.stack([half_l, half_w], -1),
         torch.stack([-half_l, half_w], -1), torch.stack([-half_l, -half_w], -1)], dim=-2)
    cos, sin = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    x = local[..., 0] * cos - local[..., 1] * sin + boxes[..., None, 0]
    y = local[..., 0] * sin + local[..., 1] * cos + boxes[..., None, 1]
    return torch.stack([x, y], dim=-1)


def _cross(o: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def _inside(points: torch.Tensor, poly: torch.Tensor, tol: torch.Tensor) -> torch.Tensor:
    """Which of ``points [K, P, 2]`` lie in the CCW quadrilaterals ``poly [K, 4, 2]``."""
    start = poly[:, None, :, :]
    end = poly.roll(-1, dims=1)[:, None, :, :]
    side = _cross(start, end, points[:, :, None, :])
    return (side >= -tol[:, None, None]).all(dim=-1)


def _edge_crossings(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Crossing points ``[K, 16, 2]`` of the 4x4 edge pairs and their validity."""
    p, r = a[:, :, None, :], (a.roll(-1, dims=1) - a)[:, :, None, :]
    q, s = b[:, None, :, :], (b.roll(-1, dims=1) - b)[:, None, :, :]
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / torch.where(denom == 0, 1.0, denom)
    u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / torch.where(denom == 0, 1.0, denom)
    valid = (denom.abs() > _EPS) & (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
    points = p + t[..., None] * r
    return points.reshape(len(a), 16, 2), valid.reshape(len(a), 16)


def bev_intersection_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Intersection area of paired BEV rectangles given as CCW corners ``[K, 4, 2]``."""
    if len(a) == 0:
        return a.new_zeros(0)
    scale = torch.maximum(a.abs().amax(dim=(1, 2)), b.abs().amax(dim=(1, 2))).clamp_min(1.0)
    tol = _EPS * scale * scale
    crossings, crossing_ok = _edge_crossings(a, b)
    points = torch.cat([a, b, crossings], dim=1)
    valid = torch.cat([_inside(a, b, tol), _inside(b, a, tol), crossing_ok], dim=1)
    count = valid.sum(dim=1, keepdim=True)
    centre = (points * valid[..., None]).sum(dim=1) / count.clamp_min(1)
    angle = torch.atan2(points[..., 1] - centre[:, None, 1], points[..., 0] - centre[:, None, 0])
    angle = torch.where(valid, angle, torch.full_like(angle, 10.0))  # invalid points sort last
    order = angle.argsort(dim=1)
    points = points.gather(1, order[..., None].expand(-1, -1, 2))
    valid = valid.gather(1, order)
    # invalid slots repeat the first vertex, so the closing edge is counted once and the rest are 0
    points = torch.where(valid[..., None], points, points[:, :1, :])
    nxt = points.roll(-1, dims=1)
    area = 0.5 * (points[..., 0] * nxt[..., 1] - points[..., 1] * nxt[..., 0]).sum(dim=1)
    return torch.where(count.squeeze(1) >= 3, area.abs(), torch.zeros_like(area))


def box_iou_3d_pairwise(boxes1: torch.Tensor, boxes2: torch.Tensor) -> torch.Tensor:
    """Rotated 3D IoU of aligned pairs ``boxes1[k]``, ``boxes2[k]``.

    Args:
        boxes1: decoded boxes ``[K, >=7]``.
        boxes2: decoded boxes ``[K, >=7]``.

    Returns:
        IoU ``[K]`` in the dtype of ``boxes1`` (float64 for integer input).

    Raises:
        ShapeError: if the inputs are not ``[K, >=7]`` with the same ``K``.
    """
    _check_boxes("boxes1", boxes1)
    _check_boxes("boxes2", boxes2)
    if len(boxes1) != len(boxes2):
        raise ShapeError(f"Expected `boxes1` and `boxes2` to pair up, got {len(boxes1)} and {len(boxes2)} boxes")
    out_dtype = boxes1.dtype if boxes1.is_floating_point() else torch.float64
    a, b = boxes1[:, :7].to(torch.float64), boxes2[:, :7].to(torch.float64)
    area = bev_intersection_area(bev_corners(a), bev_corners(b))
    top = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    bottom = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    inter = area * (top - bottom).clamp_min(0)
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    return torch.where(union > 0, inter / union.clamp_min(1e-300), torch.zeros_like(inter)).to(out_dtype)


def box_iou_3d(boxes1: torch.Tensor, boxes2: torch.Tensor, chunk_size: int = 65536) -> torch.Tensor:
    """Rotated 3D IoU matrix of decoded nuScenes boxes (yaw about z).

    Pairs whose BEV circumscribed circles do not touch are 0 without polygon work.

    Args:
        boxes1: decoded boxes ``[N, >=7]`` ``(x, y, z, w, l, h, yaw, ...)``.
        boxes2: decoded boxes ``[M, >=7]``.
        chunk_size: pairs processed at once (bounds memory at about 1 KiB per pair).

    Returns:
        IoU ``[N, M]`` in the dtype of ``boxes1`` (float64 for integer input).

    Raises:
        ShapeError: if an input is not ``[*, >=7]``.

    Example:
        >>> a = torch.tensor([[0.0, 0, 0, 2, 4, 2, 0]])
        >>> b = torch.tensor([[1.0, 0, 0, 2, 4, 2, 0], [0.0, 0, 0, 2, 4, 2, 1.5707963]])
        >>> box_iou_3d(a, b).round(decimals=4)
        tensor([[0.6000, 0.3333]])
    """
    _check_boxes("boxes1", boxes1)
    _check_boxes("boxes2", boxes2)
    out_dtype = boxes1.dtype if boxes1.is_floating_point() else torch.float64
    a, b = boxes1[:, :7].to(torch.float64), boxes2[:, :7].to(torch.float64)
    out = torch.zeros(len(a), len(b), dtype=torch.float64)
    if len(a) == 0 or len(b) == 0:
        return out.to(out_dtype)
    radius_a = torch.hypot(a[:, 3], a[:, 4]) / 2
    radius_b = torch.hypot(b[:, 3], b[:, 4]) / 2
    centre_gap = torch.cdist(a[:, :2], b[:, :2])
    near = centre_gap <= radius_a[:, None] + radius_b[None, :] + 1e-6
    rows, cols = near.nonzero(as_tuple=True)
    for start in range(0, len(rows), chunk_size):
        r, c = rows[start:start + chunk_size], cols[start:start + chunk_size]
        out[r, c] = box_iou_3d_pairwise(a[r], b[c])
    return out.to(out_dtype)


def scale_iou(boxes1: torch.Tensor, boxes2: torch.Tensor) -> torch.Tensor:
    """nuScenes ``scale_iou`` matrix: IoU of the sizes alone (centres and headings aligned).

    Args:
        boxes1: decoded boxes ``[N, >=6]`` (only ``w, l, h`` at columns 3..5 are used).
        boxes2: decoded boxes ``[M, >=6]``.

    Returns:
        ``prod(min(wlh)) / (vol1 + vol2 - prod(min(wlh)))``, ``[N, M]``, dtype of ``boxes1``.

    Raises:
        ShapeError: if an input is not ``[*, >=6]``.

    Example:
        >>> scale_iou(torch.tensor([[0.0, 0, 0, 1, 2, 1]]), torch.tensor([[9.0, 9, 9, 1, 1, 1]]))
        tensor([[0.5000]])
    """
    for name, boxes in (("boxes1", boxes1), ("boxes2", boxes2)):
        if not isinstance(boxes, torch.Tensor) or boxes.ndim != 2 or boxes.shape[-1] < 6:
            shape = tuple(boxes.shape) if isinstance(boxes, torch.Tensor) else type(boxes).__name__
            raise ShapeError(f"Expected `{name}` to be a tensor [N, >=6] of decoded boxes, got {shape}")
    out_dtype = boxes1.dtype if boxes1.is_floating_point() else torch.float64
    size1, size2 = boxes1[:, 3:6].to(torch.float64), boxes2[:, 3:6].to(torch.float64)
    inter = torch.minimum(size1[:, None, :], size2[None, :, :]).prod(dim=-1)
    union = size1.prod(dim=-1)[:, None] + size2.prod(dim=-1)[None, :] - inter
    return (inter / union).to(out_dtype)
