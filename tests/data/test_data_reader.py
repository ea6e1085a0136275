"""Round trip generator -> nuScenes files -> reader, and the devkit velocity rules."""

from __future__ import annotations

import collections
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mta_plugin.boxes import ATTRIBUTES, DETECTION_CLASSES
from mta_plugin.data import CAMERA_NAMES, NuScenesReader, NuScenesTables
from mta_plugin.errors import DataFormatError


def _read(root: Path):
    reader = NuScenesReader(NuScenesTables(root, "v1.0-trainval"))
    return reader.read()


def _angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


def test_round_trip_boxes_velocities_labels(tiny_dataset) -> None:
    samples, report = _read(tiny_dataset.root)
    assert len(samples) == tiny_dataset.num_samples
    truth = tiny_dataset.annotations
    checked = 0
    for sample in samples:
        for i, token in enumerate(sample.ann_tokens):
            gt = truth[token]
            assert gt.sample_token == sample.token
            np.testing.assert_allclose(
                sample.boxes[i, [0, 1, 2, 3, 4, 5, 7, 8]],
                gt.box[[0, 1, 2, 3, 4, 5, 7, 8]],
                atol=1e-5,
            )
            assert _angle_diff(sample.boxes[i, 6], gt.box[6]) < 1e-5
            assert DETECTION_CLASSES[sample.labels[i]] == gt.detection
            expected_attr = ATTRIBUTES.index(gt.attribute) if gt.attribute else -1
            assert sample.attributes[i] == expected_attr
            assert sample.num_lidar_pts[i] == gt.num_lidar_pts
            assert sample.num_radar_pts[i] == gt.num_radar_pts
            checked += 1
    kept = [a for a in truth.values() if a.detection is not None]
    assert checked == len(kept) == report.num_objects
    moving = [a for a in kept if math.hypot(a.box[7], a.box[8]) > 0.5]
    assert moving, "the tiny dataset should contain moving objects"
    # Ignored categories are dropped and counted by name.
    expected_dropped = collections.Counter(
        a.category for a in truth.values() if a.detection is None
    )
    assert report.dropped_categories == expected_dropped
    assert (
        report.zero_velocity_fallbacks == 0
    )  # 3 samples per scene: every instance has a neighbour


def test_scene_meta_from_descriptions(tiny_dataset) -> None:
    samples, _ = _read(tiny_dataset.root)
    for sample in samples:
        weather, time_of_day = tiny_dataset.scene_conditions[sample.scene_name]
        assert (sample.weather, sample.time_of_day) == (weather, time_of_day)
    conditions = set(tiny_dataset.scene_conditions.values())
    assert any(w == "rainy" for w, _ in conditions) and any(t == "night" for _, t in conditions)


def test_cameras_in_bevformer_order_with_calibration(tiny_dataset) -> None:
    samples, _ = _read(tiny_dataset.root)
    calib = json.loads((tiny_dataset.root / "v1.0-trainval/calibrated_sensor.json").read_text())
    for sample in samples[:2]:
        assert tuple(c.channel for c in sample.cameras) == CAMERA_NAMES
        for cam in sample.cameras:
            assert cam.path.is_file() and (cam.width, cam.height) == (64, 36)
            # Same ego pose for all sensors of a synthetic sample: cam2ego is the calibration.
            rec = next(c for c in calib if np.allclose(c["translation"], cam.cam2ego[:3, 3]))
            w, x, y, z = rec["rotation"]
            np.testing.assert_allclose(
                cam.cam2ego[:3, :3], Rotation.from_quat([x, y, z, w]).as_matrix(), atol=1e-9
            )


def _edit(root: Path, table: str, fn) -> None:
    path = root / "v1.0-trainval" / f"{table}.json"
    records = json.loads(path.read_text())
    path.write_text(json.dumps(fn(records)))


def _yaw_matrix(yaw: float) -> np.ndarray:
    return Rotation.from_euler("z", yaw).as_matrix()


def test_velocity_centred_difference_with_uneven_timestamps(tiny_copy: Path) -> None:
    # Push the last sample of the first scene 0.7 s later: the middle annotation's velocity
    # becomes (p2 - p0) / 1.7 s (devkit centred difference), rotated into the ego frame.
    scene = json.loads((tiny_copy / "v1.0-trainval/scene.json").read_text())[0]
    samples = {
        s["token"]: s for s in json.loads((tiny_copy / "v1.0-trainval/sample.json").read_text())
    }
    last = scene["last_sample_token"]
    _edit(
        tiny_copy,
        "sample",
        lambda rs: [
            {**r, "timestamp": r["timestamp"] + 700_000} if r["token"] == last else r for r in rs
        ],
    )
    middle = samples[samples[scene["first_sample_token"]]["next"]]
    anns = json.loads((tiny_copy / "v1.0-trainval/sample_annotation.json").read_text())
    by_token = {a["token"]: a for a in anns}
    reader = NuScenesReader(NuScenesTables(tiny_copy, "v1.0-trainval"))
    records, _ = reader.read([scene["name"]])
    record = next(r for r in records if r.token == middle["token"])
    ego = json.loads((tiny_copy / "v1.0-trainval/ego_pose.json").read_text())
    sd = json.loads((tiny_copy / "v1.0-trainval/sample_data.json").read_text())
    lidar_pose_token = next(
        d["ego_pose_token"]
        for d in sd
        if d["sample_token"] == middle["token"] and "LIDAR_TOP" in d["filename"]
    )
    q = next(e for e in ego if e["token"] == lidar_pose_token)["rotation"]
    ego_yaw = 2 * math.atan2(q[3], q[0])
    for i, token in enumerate(record.ann_tokens):
        ann = by_token[token]
        p0 = np.array(by_token[ann["prev"]]["translation"])
        p2 = np.array(by_token[ann["next"]]["translation"])
        v_global = (p2 - p0) / 1.7
        expected = _yaw_matrix(-ego_yaw) @ v_global
        np.testing.assert_allclose(record.boxes[i, 7:9], expected[:2], atol=1e-6)


def test_velocity_nan_rules_become_zero(tiny_copy: Path) -> None:
    # A gap over 3 s between the neighbours of a centred difference gives NaN -> 0 velocity.
    scene = json.loads((tiny_copy / "v1.0-trainval/scene.json").read_text())[0]
    last = scene["last_sample_token"]
    _edit(
        tiny_copy,
        "sample",
        lambda rs: [
            {**r, "timestamp": r["timestamp"] + 5_000_000} if r["token"] == last else r for r in rs
        ],
    )
    reader = NuScenesReader(NuScenesTables(tiny_copy, "v1.0-trainval"))
    records, report = reader.read([scene["name"]])
    middle = records[1]
    assert np.all(middle.boxes[:, 7:9] == 0.0)
    # The last sample's backward difference (gap 5.5 s > 1.5 s) is NaN -> 0 too.
    assert np.all(records[2].boxes[:, 7:9] == 0.0)
    assert report.zero_velocity_fallbacks == 2 * middle.num_objects


def test_camera_chain_uses_each_sensor_ego_pose(tiny_copy: Path) -> None:
    # Give CAM_FRONT's ego pose of one sample a different pose than LIDAR_TOP's: cam2ego must
    # still map camera points to the ego frame of the lidar, through the global frame.
    sd = json.loads((tiny_copy / "v1.0-trainval/sample_data.json").read_text())
    cam = next(d for d in sd if "CAM_FRONT__" in d["filename"])
    moved = {"translation": [1.0, -2.0, 0.3], "rotation": [math.cos(0.1), 0.0, 0.0, math.sin(0.1)]}

    def shift(records):
        out = []
        for r in records:
            if r["token"] == cam["ego_pose_token"]:
                t = np.array(r["translation"]) + moved["translation"]
                rot = Rotation.from_quat(
                    [*r["rotation"][1:], r["rotation"][0]]
                ) * Rotation.from_euler("z", 0.2)
                x, y, z, w = rot.as_quat()
                r = {**r, "translation": t.tolist(), "rotation": [w, x, y, z]}
            out.append(r)
        return out

    _edit(tiny_copy, "ego_pose", shift)
    tables = NuScenesTables(tiny_copy, "v1.0-trainval")
    samples, _ = NuScenesReader(tables).read()
    sample = next(s for s in samples if s.token == cam["sample_token"])
    cam2ego = sample.cameras[0].cam2ego

    def pose(rec) -> np.ndarray:
        w, x, y, z = rec["rotation"]
        t = np.eye(4)
        t[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
        t[:3, 3] = rec["translation"]
        return t

    lidar = next(
        d for d in sd if d["sample_token"] == cam["sample_token"] and "LIDAR" in d["filename"]
    )
    global_from_lidar_ego = pose(tables.get("ego_pose", lidar["ego_pose_token"]))
    global_from_cam = pose(tables.get("ego_pose", cam["ego_pose_token"])) @ pose(
        tables.get("calibrated_sensor", cam["calibrated_sensor_token"])
    )
    point_global = np.array([1200.0, 800.0, 1.0, 1.0])
    point_cam = np.linalg.inv(global_from_cam) @ point_global
    expected = np.linalg.inv(global_from_lidar_ego) @ point_global
    np.testing.assert_allclose(cam2ego @ point_cam, expected, atol=1e-6)


def test_reference_falls_back_to_cam_front_and_errors_without_both(tiny_copy: Path) -> None:
    before, _ = _read(tiny_copy)
    _edit(tiny_copy, "sample_data", lambda rs: [r for r in rs if "LIDAR_TOP" not in r["filename"]])
    after, _ = _read(tiny_copy)
    # Synthetic sensors share one pose per sample, so the boxes are unchanged.
    for a, b in zip(before, after, strict=True):
        np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-9)
    _edit(
        tiny_copy, "sample_data", lambda rs: [r for r in rs if "CAM_FRONT__" not in r["filename"]]
    )
    with pytest.raises(DataFormatError, match="LIDAR_TOP.*CAM_FRONT|CAM_FRONT"):
        _read(tiny_copy)


def test_non_key_frames_are_ignored(tiny_copy: Path) -> None:
    before, _ = _read(tiny_copy)
    sd_path = tiny_copy / "v1.0-trainval/sample_data.json"
    records = json.loads(sd_path.read_text())
    sweep = {**records[0], "token": "f" * 32, "is_key_frame": False, "ego_pose_token": "missing"}
    sd_path.write_text(json.dumps([*records, sweep]))
    after, _ = _read(tiny_copy)
    assert [s.token for s in after] == [s.token for s in before]
