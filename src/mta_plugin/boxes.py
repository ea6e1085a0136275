"""nuScenes box conventions shared by the data readers, the reference stack and the metrics.

Two box layouts are used throughout the package:

* **decoded boxes** ``(x, y, z, w, l, h, yaw, vx, vy)`` in the ego frame, metres,
  radians and metres/second. ``(x, y, z)`` is the box *centre*, ``w, l, h`` follow
  nuScenes' ``wlh`` (``l`` along the heading, ``w`` across it), ``yaw`` is the
  heading about +z measured from +x.
* **box code** ``(cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy)``:
  the 10-value regression target of BEVFormer's ``all_bbox_preds``.

Class and attribute names follow nuScenes' ``detection_cvpr_2019`` configuration.
"""

from __future__ import annotations

import torch

DETECTION_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
"""The 10 nuScenes detection classes, in mmdet3d / BEVFormer order (class index = position)."""

ATTRIBUTES: tuple[str, ...] = (
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)
"""The 8 nuScenes attributes, sorted by name as in nuscenes-devkit."""

CLASS_RANGES: dict[str, float] = {
    "car": 50.0,
    "truck": 50.0,
    "bus": 50.0,
    "trailer": 50.0,
    "construction_vehicle": 50.0,
    "pedestrian": 40.0,
    "motorcycle": 40.0,
    "bicycle": 40.0,
    "traffic_cone": 30.0,
    "barrier": 30.0,
}
"""Evaluation range per class in metres (``detection_cvpr_2019``)."""

CATEGORY_TO_DETECTION: dict[str, str] = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.construction": "construction_vehicle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.trailer": "trailer",
    "movable_object.barrier": "barrier",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
}
"""nuScenes general category names mapped to detection classes; others are ignored."""

BOX_CODE_SIZE = 10
DECODED_BOX_SIZE = 9


def encode_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """Turn decoded boxes ``[..., 9]`` into BEVFormer box codes ``[..., 10]``.

    Example:
        >>> b = torch.tensor([[1.0, 2.0, 0.5, 2.0, 4.0, 1.5, 0.0, 0.1, 0.2]])
        >>> encode_boxes(b).round(decimals=3)
        tensor([[1.0000, 2.0000, 0.6930, 1.3860, 0.5000, 0.4050, 0.0000, 1.0000, 0.1000,
                 0.2000]])
    """
    if boxes.shape[-1] != DECODED_BOX_SIZE:
        raise ValueError(f"Expected decoded boxes with last dim {DECODED_BOX_SIZE}, got {tuple(boxes.shape)}")
    x, y, z, w, l, h, yaw, vx, vy = boxes.unbind(-1)
    return torch.stack(
        [x, y, w.clamp_min(1e-3).log(), l.clamp_min(1e-3).log(), z, h.clamp_min(1e-3).log(),
         yaw.sin(), yaw.cos(), vx, vy],
        dim=-1,
    )


def decode_boxes(codes: torch.Tensor) -> torch.Tensor:
    """Turn BEVFormer box codes ``[..., 10]`` into decoded boxes ``[..., 9]``.

    Example:
        >>> c = torch.tensor([[1.0, 2.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0]])
        >>> decode_boxes(c)
        tensor([[1.0000, 2.0000, 0.5000, 1.0000, 1.0000, 1.0000, 1.5708, 0.0000, 0.0000]])
    """
    if codes.shape[-1] != BOX_CODE_SIZE:
        raise ValueError(f"Expected box codes with last dim {BOX_CODE_SIZE}, got {tuple(codes.shape)}")
    cx, cy, lw, ll, cz, lh, s, c, vx, vy = codes.unbind(-1)
    return torch.stack([cx, cy, cz, lw.exp(), ll.exp(), lh.exp(), torch.atan2(s, c), vx, vy], dim=-1)
