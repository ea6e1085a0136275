"""Geometry helpers against scipy's rotations and hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mta_plugin.data.cameras import CAMERA_RIG
from mta_plugin.data.geometry import (
    box_corners,
    invert_pose,
    matrix_to_quaternion,
    pose_matrix,
    project_points,
    quaternion_to_matrix,
    yaw_of_matrix,
)


def test_quaternion_to_matrix_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(20, 4)):
        w, x, y, z = q / np.linalg.norm(q)
        expected = Rotation.from_quat([x, y, z, w]).as_matrix()  # scipy is scalar-last
        np.testing.assert_allclose(quaternion_to_matrix(q), expected, atol=1e-12)


def test_matrix_to_quaternion_round_trip() -> None:
    for rot in Rotation.random(20, random_state=1):
        m = rot.as_matrix()
        np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(m)), m, atol=1e-12)


def test_invert_pose_and_yaw() -> None:
    t = pose_matrix([math.cos(0.4), 0.0, 0.0, math.sin(0.4)], [3.0, -2.0, 1.0])
    np.testing.assert_allclose(invert_pose(t) @ t, np.eye(4), atol=1e-12)
    assert yaw_of_matrix(t[:3, :3]) == pytest.approx(0.8)


def test_box_corners_hand_computed_for_a_rotated_box() -> None:
    # l = 4 along the heading (+y after a 90 deg yaw), w = 2 across it, bottom at z = 0.
    corners = box_corners(np.array([[10.0, 5.0, 1.0, 2.0, 4.0, 2.0, math.pi / 2]]))[0]
    np.testing.assert_allclose(corners[0], [9.0, 7.0, 0.0], atol=1e-12)  # front-left
    np.testing.assert_allclose(corners[1], [11.0, 7.0, 0.0], atol=1e-12)  # front-right
    np.testing.assert_allclose(corners[6], [11.0, 3.0, 2.0], atol=1e-12)  # back-right top


def test_front_camera_projects_a_point_ahead_to_the_principal_point() -> None:
    cam = CAMERA_RIG[0]
    k = cam.intrinsic((1600, 900))
    ahead = np.array([cam.translation[0] + 20.0, cam.translation[1], cam.translation[2]])
    in_cam = (ahead - np.asarray(cam.translation)) @ cam.ego_from_camera_rotation()
    np.testing.assert_allclose(in_cam, [0.0, 0.0, 20.0], atol=1e-12)
    np.testing.assert_allclose(project_points(k, in_cam), k[:2, 2], atol=1e-9)
    # A point 1 m to the left (+y in ego) lands left of the centre (smaller u).
    assert (
        project_points(k, (ahead + [0, 1, 0] - cam.translation) @ cam.ego_from_camera_rotation())[0]
        < k[0, 2]
    )
