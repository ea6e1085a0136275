"""3D IoU of nuScenes boxes: rotated (yaw about z) and nuScenes' size-only ``scale_iou``.

Boxes are decoded ``(x, y, z, w, l, h, yaw, ...)`` with ``(x, y, z)`` the centre, ``l``
along the heading and ``w`` across it (see :mod:`mta_plugin.boxes`). The rotated IoU is
``area(BEV_a ∩ BEV_b) * overlap_z / (vol_a + vol_b - that)``.

Each pair is computed in the frame of its first box: the centre offset
``centre_b - centre_a`` is taken first (exact for nearby boxes, whatever their distance
from the origin), box ``b`` is rotated into ``a``'s axes, and its four corners are clipped
(Sutherland-Hodgman) against the axis-aligned rectangle ``a``. Clipping against an
axis-aligned edge puts the new vertex exactly on it, and no point-in-polygon tolerance
is involved, so the result does not depend on where the boxes are or how big they are:
it agrees with exact rational arithmetic on the same float64 inputs to within
``max(1e-12, 1e-9 * IoU)`` (tested on random, near-touching and yaw-near-±π pairs) and
always lies in [0, 1]. All of it is batched in float64 numpy arrays, one array per
coordinate (fast on the few hundred pairs of a ``DenseCaptioning.update`` batch); cos, sin
and the shoelace sums go through torch, so every value is the one torch's own ops give.
"""

from __future__ import annotations

import numpy as np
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


def _torch_op(fn, values: np.ndarray) -> np.ndarray:
    """``fn`` (a torch op) of a float64 array: cos, sin and row sums stay torch's own.

    numpy's ``cos`` / ``sin`` (libm) and its pairwise ``sum`` round differently from
    torch's (SLEEF, vectorised lanes); going through torch for these three keeps every IoU
    bit-identical to the same computation on torch tensors.
    """
    return fn(torch.from_numpy(values)).numpy()


_CORNER_U = np.array([1.0, 1.0, -1.0, -1.0])  # corner signs along the length, CCW from front-right
_CORNER_V = np.array([-1.0, 1.0, 1.0, -1.0])  # and across it


def _corners_in_frame_of(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CCW corners ``x, y`` (``[K, 4]`` each) of boxes ``b`` in the frame of boxes ``a`` (centre, heading)."""
    yaws = np.stack([a[:, 6], b[:, 6]])
    (cos_a, cos_b), (sin_a, sin_b) = _torch_op(torch.cos, yaws), _torch_op(torch.sin, yaws)
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]  # exact for boxes near each other (Sterbenz)
    cx, cy = cos_a * dx + sin_a * dy, cos_a * dy - sin_a * dx
    cos_r, sin_r = cos_a * cos_b + sin_a * sin_b, cos_a * sin_b - sin_a * cos_b  # R_a^T R_b
    u = (b[:, 4] / 2)[:, None] * _CORNER_U  # exact: a sign change
    v = (b[:, 3] / 2)[:, None] * _CORNER_V
    x = cx[:, None] + u * cos_r[:, None] - v * sin_r[:, None]
    y = cy[:, None] + u * sin_r[:, None] + v * cos_r[:, None]
    return x, y


_UPPER_ONES = {m: np.triu(np.ones((m, m), dtype=np.float32)) for m in range(8, 18, 2)}
"""``keep @ _UPPER_ONES[m]``: running counts along a row of ``m`` flags, exact in float32 (a BLAS
call several times cheaper than ``cumsum`` on a few hundred short rows)."""
_FIRST = {n: np.arange(n) < np.arange(n + 1)[:, None] for n in range(4, 10)}
"""``_FIRST[n][count]``: which of ``n`` slots are the first ``count`` (a lookup, not a broadcast compare)."""


def _next_vertex(values: np.ndarray, last: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``values`` of each polygon's next vertex (cyclic over its ``last + 1`` valid ones).

    Slots past the valid ones get unspecified values; nothing reads them.
    """
    out = np.empty_like(values)
    out[:, :-1] = values[:, 1:]
    out[rows, last] = values[:, 0]
    return out


def _clip_half_plane(along: np.ndarray, across: np.ndarray, count: np.ndarray, sign: float,
                     limit: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Sutherland-Hodgman step: keep the part of each polygon with ``sign * along <= limit``.

    Args:
        along: ``[K, n]`` vertex coordinates along the clipping axis; the first ``count``
            slots of each row are the vertices of a convex polygon, in order.
        across: ``[K, n]`` the other coordinate.
        count: ``[K]`` vertices per polygon.
        sign: +1 or -1.
        limit: ``[K]`` the half-plane offset (a half side of the clipping rectangle).

    Returns:
        ``(along [K, n + 1], across [K, n + 1], count [K])``: a convex polygon loses at most
        as many vertices as it gains, plus one (beyond that, the first ``n + 1`` are kept).
    """
    k, n = along.shape
    rows, last = np.arange(k), count - 1  # count 0: the last slot gets written, and is never read
    depth = limit[:, None] - along if sign > 0 else limit[:, None] + along  # >= 0: inside
    depth_nxt = _next_vertex(depth, last, rows)
    across_nxt = _next_vertex(across, last, rows)
    valid = _FIRST[n][count]
    inside = depth >= 0
    keep = np.empty((k, n, 2), dtype=bool)  # per vertex: itself, then the crossing after it
    np.logical_and(valid, inside, out=keep[..., 0])
    np.logical_and(valid, inside != (depth_nxt >= 0), out=keep[..., 1])
    new_along = np.empty((k, n, 2))
    new_along[..., 0] = along
    new_along[..., 1] = (sign * limit)[:, None]  # exactly on the clipping edge
    new_across = np.empty((k, n, 2))
    new_across[..., 0] = across
    new_across[..., 1] = across + depth / (depth - depth_nxt) * (across_nxt - across)  # signs differ
    return _compact(new_along, new_across, keep.reshape(k, 2 * n), n + 1)


def _compact(along: np.ndarray, across: np.ndarray, keep: np.ndarray,
             width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first ``width`` kept candidates of each polygon, in order (``keep [K, m]``, ``m`` in 8..16)."""
    k, m = keep.shape
    slot = keep.astype(np.float32) @ _UPPER_ONES[m]  # 1 + destination if kept
    source = np.flatnonzero(keep & (slot <= width))
    dest = (source // m) * width + slot.ravel()[source].astype(np.intp) - 1
    out_along, out_across = np.zeros(k * width), np.zeros(k * width)
    out_along[dest] = along.ravel()[source]
    out_across[dest] = across.ravel()[source]
    count = np.minimum(slot[:, -1], width).astype(np.intp)
    return out_along.reshape(k, width), out_across.reshape(k, width), count


def _polygon_area(x: np.ndarray, y: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Shoelace area of ``[K, n]`` polygons, relative to their first vertex (small terms)."""
    valid = _FIRST[x.shape[1]][count]
    rel_x, rel_y = np.where(valid, x - x[:, :1], 0.0), np.where(valid, y - y[:, :1], 0.0)
    nxt_x = np.concatenate([rel_x[:, 1:], rel_x[:, :1]], axis=1)  # invalid slots sit at the first
    nxt_y = np.concatenate([rel_y[:, 1:], rel_y[:, :1]], axis=1)  # vertex: they add nothing
    return 0.5 * np.abs(_torch_op(lambda t: t.sum(dim=1), rel_x * nxt_y - rel_y * nxt_x))


def _bev_overlap_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`bev_overlap_area` on float64 arrays ``[K, >=7]``."""
    if len(a) == 0:
        return np.zeros(0)
    with np.errstate(all="ignore"):  # slots past the valid ones may hold anything; never read
        x, y = _corners_in_frame_of(a, b)
        count = np.full(len(a), 4)
        half_l, half_w = a[:, 4] / 2, a[:, 3] / 2
        x, y, count = _clip_half_plane(x, y, count, 1.0, half_l)
        x, y, count = _clip_half_plane(x, y, count, -1.0, half_l)
        y, x, count = _clip_half_plane(y, x, count, 1.0, half_w)
        y, x, count = _clip_half_plane(y, x, count, -1.0, half_w)
        return np.where(count >= 3, _polygon_area(x, y, count), 0.0)


def pair_iou_numpy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated 3D IoU of aligned pairs of float64 boxes ``a[k]``, ``b[k]`` (``[K, >=7]`` arrays).

    The kernel of :func:`box_iou_3d_pairwise` (and of ``DenseCaptioning.update``, once per
    batch), on arrays so callers that hold numpy data skip the tensor round trip. Inputs
    are not checked.
    """
    area = _bev_overlap_area(a, b)
    with np.errstate(all="ignore"):  # non-finite input gives NaN, as torch did, without a warning
        dz = b[:, 2] - a[:, 2]  # heights in a's frame too
        top = np.minimum(a[:, 5] / 2, dz + b[:, 5] / 2)
        bottom = np.maximum(-a[:, 5] / 2, dz - b[:, 5] / 2)
        inter = area * np.maximum(top - bottom, 0.0)
        union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
        iou = np.where(union > 0, inter / np.maximum(union, 1e-300), 0.0)
    return np.clip(iou, 0.0, 1.0)  # exact IoU lies in [0, 1]; rounding may not


def bev_overlap_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """BEV intersection area of paired decoded boxes ``a[k]``, ``b[k]`` (float64, ``[K, >=7]``).

    Box ``b`` is clipped in the frame of box ``a`` against its four sides, so every new
    vertex lies exactly on a side of ``a`` (see the module docstring).
    """
    area = _bev_overlap_area(_as_array(a), _as_array(b))
    return torch.from_numpy(area).to(a.device)


def _as_array(boxes: torch.Tensor) -> np.ndarray:
    return boxes.detach()[:, :7].to("cpu", torch.float64).numpy()


def box_iou_3d_pairwise(boxes1: torch.Tensor, boxes2: torch.Tensor) -> torch.Tensor:
    """Rotated 3D IoU of aligned pairs ``boxes1[k]``, ``boxes2[k]``.

    Args:
        boxes1: decoded boxes ``[K, >=7]``.
        boxes2: decoded boxes ``[K, >=7]``.

    Returns:
        IoU ``[K]`` in the dtype of ``boxes1`` (float64 for integer input), on its device.
        Computed on the CPU in float64 (:func:`pair_iou_numpy`).

    Raises:
        ShapeError: if the inputs are not ``[K, >=7]`` with the same ``K``.
    """
    _check_boxes("boxes1", boxes1)
    _check_boxes("boxes2", boxes2)
    if len(boxes1) != len(boxes2):
        raise ShapeError(f"Expected `boxes1` and `boxes2` to pair up, got {len(boxes1)} and {len(boxes2)} boxes")
    out_dtype = boxes1.dtype if boxes1.is_floating_point() else torch.float64
    iou = torch.from_numpy(pair_iou_numpy(_as_array(boxes1), _as_array(boxes2)))
    return iou.to(boxes1.device, out_dtype)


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
