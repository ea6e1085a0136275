"""Rigid transforms, quaternions and pinhole projection in nuScenes conventions.

Quaternions are ``[w, x, y, z]`` (nuScenes / pyquaternion order). A pose ``(rotation,
translation)`` maps points of a child frame into its parent frame:
``p_parent = R @ p_child + t``. Camera frames are x right, y down, z forward (optical axis);
the ego frame is x forward, y left, z up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

# ego_from_camera for a camera looking along ego +x: camera z -> ego x, camera x -> ego -y,
# camera y -> ego -z.
EGO_FROM_FORWARD_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def quaternion_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` of a quaternion ``[w, x, y, z]`` (normalised first).

    Example:
        >>> quaternion_to_matrix([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]).round(6)
        array([[ 0., -1.,  0.],
               [ 1.,  0.,  0.],
               [ 0.,  0.,  1.]])
    """
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(m: np.ndarray) -> np.ndarray:
    """Quaternion ``[w, x, y, z]`` (with ``w >= 0``) of a rotation matrix ``[3, 3]``.

    Example:
        >>> matrix_to_quaternion(np.eye(3))
        array([1., 0., 0., 0.])
    """
    m = np.asarray(m, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    out = np.asarray(q)
    out = out / np.linalg.norm(out)
    return -out if out[0] < 0 else out


def yaw_quaternion(yaw: float) -> list[float]:
    """Quaternion ``[w, x, y, z]`` of a rotation by ``yaw`` radians about +z."""
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


def rotation_z(yaw: float) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` about +z by ``yaw`` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of_matrix(m: np.ndarray) -> np.ndarray:
    """Heading about +z of rotation matrices ``[..., 3, 3]``: the angle of their x axis in xy."""
    return np.arctan2(m[..., 1, 0], m[..., 0, 0])


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def pose_matrix(rotation: Sequence[float] | np.ndarray, translation: Sequence[float]) -> np.ndarray:
    """Homogeneous ``[4, 4]`` parent_from_child transform of a nuScenes pose.

    Args:
        rotation: Quaternion ``[w, x, y, z]`` or a ``[3, 3]`` matrix.
        translation: ``[x, y, z]`` of the child origin in the parent frame.
    """
    rot = np.asarray(rotation, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = rot if rot.shape == (3, 3) else quaternion_to_matrix(rot)
    out[:3, 3] = np.asarray(translation, dtype=np.float64)
    return out


def invert_pose(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid ``[4, 4]`` transform (transpose rotation, rotate back translation)."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a ``[4, 4]`` transform to points ``[..., 3]``."""
    return points @ t[:3, :3].T + t[:3, 3]


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Eight corners ``[n, 8, 3]`` of decoded boxes ``[n, >=7]`` ``(x, y, z, w, l, h, yaw, ...)``.

    Corner order: bottom face ``0-3`` then top face ``4-7``, each going front-left
    (``+l/2, +w/2``), front-right, back-right, back-left in the box frame. Corners 0, 1, 4, 5
    are on the front face (the side the heading points to).

    Example:
        >>> box_corners(np.array([[0.0, 0.0, 1.0, 2.0, 4.0, 2.0, 0.0]]))[0, :4]
        array([[ 2.,  1.,  0.],
               [ 2., -1.,  0.],
               [-2., -1.,  0.],
               [-2.,  1.,  0.]])
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, np.shape(boxes)[-1])
    signs_l = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64) * 0.5
    signs_w = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64) * 0.5
    signs_h = np.array([-1, -1, -1, -1, 1, 1, 1, 1], dtype=np.float64) * 0.5
    local = np.stack(
        [
            signs_l[None] * boxes[:, 4:5],
            signs_w[None] * boxes[:, 3:4],
            signs_h[None] * boxes[:, 5:6],
        ],
        axis=-1,
    )
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1] + boxes[:, 0:1]
    y = s * local[..., 0] + c * local[..., 1] + boxes[:, 1:2]
    z = local[..., 2] + boxes[:, 2:3]
    return np.stack([x, y, z], axis=-1)


def project_points(intrinsic: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points ``[..., 3]`` to pixels ``[..., 2]`` (``z > 0``)."""
    uvw = points_cam @ np.asarray(intrinsic, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]
