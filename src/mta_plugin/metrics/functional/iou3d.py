"""3D IoU of nuScenes boxes: rotated (yaw about z) and nuScenes' size-only ``scale_iou``.

Boxes are decoded ``(x, y, z, w, l, h, yaw, ...)`` with ``(x, y, z)`` the centre, ``l``
along the heading and ``w`` across it (see :mod:`mta_plugin.boxes`). The rotated IoU is
``area(BEV_a ∩ BEV_b) * overlap_z / (vol_a + vol_b - that)``.

Each pair is computed in the frame of its first box (issue 11): the centre offset
``centre_b - centre_a`` is taken first (exact for nearby boxes, whatever their distance
from the origin), box ``b`` is rotated into ``a``'s axes, and its four corners are clipped
(Sutherland-Hodgman) against the axis-aligned rectangle ``a``. Clipping against an
axis-aligned edge puts the new vertex exactly on it, and no point-in-polygon tolerance
is involved, so the result does not depend on where the boxes are or how big they are:
it agrees with exact rational arithmetic on the same float64 inputs to within
``max(1e-12, 1e-9 * IoU)`` (tested on random, near-touching and yaw-near-±π pairs) and
always lies in [0, 1]. All of it is batched in torch, float64 inside.
"""

from __future__ import annotations

import torch

from mta_plugin.errors import ShapeError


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


def _corners_in_frame_of(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """CCW corners ``[K, 4, 2]`` of boxes ``b`` in the frame of boxes ``a`` (centre, heading)."""
    cos_a, sin_a = torch.cos(a[:, 6]), torch.sin(a[:, 6])
    cos_b, sin_b = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]  # exact for boxes near each other (Sterbenz)
    cx, cy = cos_a * dx + sin_a * dy, cos_a * dy - sin_a * dx
    cos_r, sin_r = cos_a * cos_b + sin_a * sin_b, cos_a * sin_b - sin_a * cos_b  # R_a^T R_b
    half_l, half_w = b[:, 4] / 2, b[:, 3] / 2
    u = torch.stack([half_l, half_l, -half_l, -half_l], dim=1)
    v = torch.stack([-half_w, half_w, half_w, -half_w], dim=1)
    x = cx[:, None] + u * cos_r[:, None] - v * sin_r[:, None]
    y = cy[:, None] + u * sin_r[:, None] + v * cos_r[:, None]
    return torch.stack([x, y], dim=-1)


def _clip_half_plane(poly: torch.Tensor, valid: torch.Tensor, axis: int, sign: float,
                     limit: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One Sutherland-Hodgman step: keep the part of each polygon with ``sign * p[axis] <= limit``.

    Args:
        poly: ``[K, n, 2]`` convex polygons, valid vertices first and in order.
        valid: ``[K, n]`` which vertices exist.
        axis: 0 (x) or 1 (y).
        sign: +1 or -1.
        limit: ``[K]`` the half-plane offset (a half side of the clipping rectangle).

    Returns:
        ``(poly [K, n + 1, 2], valid [K, n + 1])``: a convex polygon loses at most as many
        vertices as it gains, plus one.
    """
    k, n = valid.shape
    count = valid.sum(dim=1, keepdim=True)
    index = torch.arange(n, device=poly.device).expand(k, n)
    nxt_index = torch.where(index + 1 < count, index + 1, torch.zeros_like(index))
    nxt = poly.gather(1, nxt_index[..., None].expand(k, n, 2))
    depth = limit[:, None] - sign * poly[..., axis]  # >= 0: inside
    depth_nxt = limit[:, None] - sign * nxt[..., axis]
    inside, inside_nxt = depth >= 0, depth_nxt >= 0
    crossing = valid & (inside != inside_nxt)
    t = depth / torch.where(crossing, depth - depth_nxt, torch.ones_like(depth))  # no cancellation: signs differ
    point = poly + t[..., None] * (nxt - poly)
    point[..., axis] = sign * limit[:, None]  # exactly on the clipping edge
    candidates = torch.stack([poly, point], dim=2).reshape(k, 2 * n, 2)
    keep = torch.stack([valid & inside, crossing], dim=2).reshape(k, 2 * n)
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, : n + 1]
    return candidates.gather(1, order[..., None].expand(k, n + 1, 2)), keep.gather(1, order)


def _polygon_area(poly: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Shoelace area of ``[K, n, 2]`` polygons, relative to their first vertex (small terms)."""
    rel = torch.where(valid[..., None], poly - poly[:, :1, :], torch.zeros_like(poly))
    nxt = rel.roll(-1, dims=1)  # invalid slots sit at the first vertex: they add nothing
    return 0.5 * (rel[..., 0] * nxt[..., 1] - rel[..., 1] * nxt[..., 0]).sum(dim=1).abs()


def bev_overlap_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """BEV intersection area of paired decoded boxes ``a[k]``, ``b[k]`` (float64, ``[K, >=7]``).

    Box ``b`` is clipped in the frame of box ``a`` against its four sides, so every new
    vertex lies exactly on a side of ``a`` (see the module docstring).
    """
    if len(a) == 0:
        return a.new_zeros(0)
    poly = _corners_in_frame_of(a, b)
    valid = torch.ones(poly.shape[:2], dtype=torch.bool, device=poly.device)
    half_l, half_w = a[:, 4] / 2, a[:, 3] / 2
    for axis, sign, limit in ((0, 1.0, half_l), (0, -1.0, half_l), (1, 1.0, half_w), (1, -1.0, half_w)):
        poly, valid = _clip_half_plane(poly, valid, axis, sign, limit)
    area = _polygon_area(poly, valid)
    return torch.where(valid.sum(dim=1) >= 3, area, torch.zeros_like(area))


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
    area = bev_overlap_area(a, b)
    dz = b[:, 2] - a[:, 2]  # heights in a's frame too
    top = torch.minimum(a[:, 5] / 2, dz + b[:, 5] / 2)
    bottom = torch.maximum(-a[:, 5] / 2, dz - b[:, 5] / 2)
    inter = area * (top - bottom).clamp_min(0)
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    iou = torch.where(union > 0, inter / union.clamp_min(1e-300), torch.zeros_like(inter))
    return iou.clamp(0.0, 1.0).to(out_dtype)  # exact IoU lies in [0, 1]; rounding may not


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
    centre_gap = torch.cdist(a[:, :2], b[:, :2], compute_mode="donot_use_mm_for_euclid_dist")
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
