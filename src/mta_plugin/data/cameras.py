"""The nuScenes sensor rig: camera names in BEVFormer order and a plausible calibration.

The reader only needs :data:`CAMERA_NAMES` (the order of the 6 images in a batch). The
synthetic generator also uses :data:`CAMERA_RIG`: yaws, mounting positions and focal lengths
close to those of the real nuScenes vehicles (1600x900 images; 5 cameras with about 64 deg
horizontal field of view, ``CAM_BACK`` with about 90 deg), scaled to the generated image size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mta_plugin.data.geometry import EGO_FROM_FORWARD_CAMERA, matrix_to_quaternion, rotation_z

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
"""The six nuScenes cameras in the order of the ``images`` axis of a batch (BEVFormer order)."""

LIDAR_NAME = "LIDAR_TOP"
"""The reference sensor whose ego pose defines a sample's ego frame."""

NUSCENES_IMAGE_SIZE: tuple[int, int] = (1600, 900)
"""(width, height) of real nuScenes camera images; :data:`CAMERA_RIG` focal lengths refer to it."""


@dataclass(frozen=True)
class CameraSpec:
    """One camera of the rig.

    Attributes:
        name: nuScenes channel name.
        yaw: Direction of the optical axis in the ego frame, radians from +x (left positive).
        translation: Mounting position ``(x, y, z)`` in the ego frame, metres.
        focal: Focal length in pixels at 1600x900.
        principal: Principal point ``(cx, cy)`` in pixels at 1600x900.
    """

    name: str
    yaw: float
    translation: tuple[float, float, float]
    focal: float
    principal: tuple[float, float]

    def intrinsic(self, image_size: tuple[int, int]) -> np.ndarray:
        """Camera matrix ``[3, 3]`` for images of ``image_size = (width, height)``."""
        sx = image_size[0] / NUSCENES_IMAGE_SIZE[0]
        sy = image_size[1] / NUSCENES_IMAGE_SIZE[1]
        return np.array(
            [
                [self.focal * sx, 0.0, self.principal[0] * sx],
                [0.0, self.focal * sy, self.principal[1] * sy],
                [0.0, 0.0, 1.0],
            ]
        )

    def ego_from_camera_rotation(self) -> np.ndarray:
        """Rotation ``[3, 3]`` taking camera-frame vectors (x right, y down, z forward) to ego."""
        return rotation_z(self.yaw) @ EGO_FROM_FORWARD_CAMERA

    def rotation_quaternion(self) -> list[float]:
        """The ``calibrated_sensor.rotation`` quaternion ``[w, x, y, z]`` of this camera."""
        return [float(v) for v in matrix_to_quaternion(self.ego_from_camera_rotation())]


def _deg(value: float) -> float:
    return math.radians(value)


CAMERA_RIG: tuple[CameraSpec, ...] = (
    CameraSpec("CAM_FRONT", _deg(0.0), (1.70, 0.02, 1.51), 1266.0, (816.0, 492.0)),
    CameraSpec("CAM_FRONT_RIGHT", _deg(-55.0), (1.55, -0.49, 1.50), 1260.0, (808.0, 495.0)),
    CameraSpec("CAM_FRONT_LEFT", _deg(55.0), (1.52, 0.49, 1.51), 1272.0, (826.0, 480.0)),
    CameraSpec("CAM_BACK", _deg(180.0), (0.03, 0.0, 1.57), 809.0, (829.0, 482.0)),
    CameraSpec("CAM_BACK_LEFT", _deg(110.0), (1.04, 0.48, 1.56), 1257.0, (792.0, 493.0)),
    CameraSpec("CAM_BACK_RIGHT", _deg(-110.0), (1.02, -0.48, 1.56), 1259.0, (807.0, 501.0)),
)
"""Synthetic calibration of the six cameras, in :data:`CAMERA_NAMES` order."""

LIDAR_TRANSLATION: tuple[float, float, float] = (0.94, 0.0, 1.84)
LIDAR_YAW: float = _deg(-90.0)
