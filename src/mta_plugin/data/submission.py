"""Predictions in the nuScenes detection submission format, for the devkit and the leaderboard.

The file the nuScenes detection server and nuscenes-devkit's ``DetectionEval`` read::

    {"meta": {"use_camera": true, "use_lidar": false, "use_radar": false,
              "use_map": false, "use_external": false},
     "results": {sample_token: [{"sample_token", "translation", "size", "rotation",
                                 "velocity", "detection_name", "detection_score",
                                 "attribute_name"}, ...], ...}}

Boxes there are in the **global** frame: ``translation`` ``[x, y, z]`` (m), ``size``
``[w, l, h]`` (m), ``rotation`` a quaternion ``[w, x, y, z]``, ``velocity`` ``[vx, vy]`` (m/s).
This package predicts decoded ego-frame boxes ``(x, y, z, w, l, h, yaw, vx, vy)`` (see
:mod:`mta_plugin.boxes`), in the ego frame of each sample's reference sensor
(:attr:`~mta_plugin.data.nuscenes_reader.SampleRecord.global_from_ego`); this module moves them
back to the global frame with that pose. The devkit measures distances between centres,
sizes, heading differences and velocity differences, all unchanged by a rigid motion, so its
numbers on this file equal ``mta-eval``'s up to floating-point round-off.

``mta-eval`` writes the file as ``nuscenes_results.json`` next to ``results.json``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mta_plugin._fileio import atomic_write_json
from mta_plugin.boxes import ATTRIBUTES, DETECTION_CLASSES
from mta_plugin.data.geometry import matrix_to_quaternion, rotation_z
from mta_plugin.errors import DataFormatError

SUBMISSION_FILE = "nuscenes_results.json"
"""Name ``mta-eval`` gives the submission file in its output folder."""
CAMERA_ONLY_META: dict[str, bool] = {
    "use_camera": True,
    "use_lidar": False,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}
"""The submission's ``meta`` for a camera-only stack such as the reference one."""
MAX_BOXES_PER_SAMPLE = 500
"""nuScenes' limit of predictions per sample (``detection_cvpr_2019``)."""


def _array(value: Any, name: str, dtype: Any) -> np.ndarray:
    if torch.is_tensor(value):
        value = value.detach().cpu().numpy()
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise DataFormatError(f"Expected `{name}` to be numeric, got {type(value).__name__}") from err


def detections_of(pred: Mapping[str, Any]) -> Mapping[str, Any]:
    """The boxes to submit: the ``det_*`` entries when a prediction has them, else the plain ones.

    The reference stack's ``predict`` returns its detections (BEVFormer's NMS-free top 300 of all query × class
    scores) as ``det_boxes`` / ``det_scores`` / ``det_labels``, apart from the captioned ``boxes``; the
    detection metric scores the ``det_*`` set, so the submission must carry the same one.
    """
    if "det_boxes" not in pred:
        return pred
    return {key: pred[f"det_{key}"] for key in ("boxes", "scores", "labels", "attributes") if f"det_{key}" in pred}


def _checked_prediction(pred: Mapping[str, Any], where: str) -> tuple[np.ndarray, ...]:
    """``(boxes [K, 9], scores [K], labels [K], attributes [K])`` of one sample, checked."""
    for key in ("boxes", "scores", "labels"):
        if key not in pred:
            raise DataFormatError(f"Expected `{where}` to have {key!r}, got keys {sorted(pred)}")
    boxes = _array(pred["boxes"], f"{where}['boxes']", np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 9:
        raise DataFormatError(
            f"Expected `{where}['boxes']` to be decoded boxes [K, 9] (x, y, z, w, l, h, yaw, vx, vy), "
            f"got shape {tuple(boxes.shape)}"
        )
    count = len(boxes)
    scores = _array(pred["scores"], f"{where}['scores']", np.float64).reshape(-1)
    labels = _array(pred["labels"], f"{where}['labels']", np.int64).reshape(-1)
    raw_attrs = pred.get("attributes")
    attrs = (np.full(count, -1, dtype=np.int64) if raw_attrs is None
             else _array(raw_attrs, f"{where}['attributes']", np.int64).reshape(-1))
    for key, arr in (("scores", scores), ("labels", labels), ("attributes", attrs)):
        if len(arr) != count:
            raise DataFormatError(f"Expected `{where}['{key}']` to have {count} entries like 'boxes', got {len(arr)}")
    if count > MAX_BOXES_PER_SAMPLE:
        raise DataFormatError(
            f"Expected at most {MAX_BOXES_PER_SAMPLE} boxes in `{where}` (nuScenes limit), got {count}; "
            "HINT: keep the top-scoring ones"
        )
    if not (np.isfinite(boxes).all() and np.isfinite(scores).all()):
        raise DataFormatError(f"Expected finite boxes and scores in `{where}`, got NaN or inf")
    if count and (boxes[:, 3:6] <= 0).any():
        raise DataFormatError(f"Expected `{where}['boxes']` sizes w, l, h > 0, got {boxes[:, 3:6].min()}")
    if count and (labels.min() < 0 or labels.max() >= len(DETECTION_CLASSES)):
        raise DataFormatError(f"Expected `{where}['labels']` in [0, {len(DETECTION_CLASSES) - 1}], got {labels}")
    if count and (attrs.min() < -1 or attrs.max() >= len(ATTRIBUTES)):
        raise DataFormatError(f"Expected `{where}['attributes']` in [-1, {len(ATTRIBUTES) - 1}], got {attrs}")
    return boxes, scores, labels, attrs


def _checked_pose(global_from_ego: Any, where: str) -> np.ndarray:
    pose = _array(global_from_ego, where, np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise DataFormatError(f"Expected `{where}` to be a finite [4, 4] pose, got shape {tuple(pose.shape)}")
    if not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6):
        raise DataFormatError(f"Expected `{where}` to have a rotation block, got a non-orthonormal matrix")
    return pose


def to_global(boxes: np.ndarray, global_from_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move decoded ego-frame boxes ``[K, 9]`` to the global frame.

    Args:
        boxes: ``(x, y, z, w, l, h, yaw, vx, vy)`` rows in the ego frame.
        global_from_ego: The sample's ``[4, 4]`` ego pose.

    Returns:
        ``(translation [K, 3], rotation [K, 4] quaternions w, x, y, z, velocity [K, 2])``.

    Example:
        >>> pose = np.eye(4); pose[:3, :3] = rotation_z(np.pi / 2); pose[:3, 3] = [100, 50, 0]
        >>> t, q, v = to_global(np.array([[10.0, 0, 1, 2, 4, 1.5, 0, 3, 0]]), pose)
        >>> t.round(6).tolist(), q.round(6).tolist(), v.round(6).tolist()
        ([[100.0, 60.0, 1.0]], [[0.707107, 0.0, 0.0, 0.707107]], [[0.0, 3.0]])
    """
    rot = global_from_ego[:3, :3]
    translation = boxes[:, :3] @ rot.T + global_from_ego[:3, 3]
    rotation = np.array([matrix_to_quaternion(rot @ rotation_z(float(yaw))) for yaw in boxes[:, 6]])
    velocity = np.concatenate([boxes[:, 7:9], np.zeros((len(boxes), 1))], axis=1) @ rot.T
    return translation, rotation.reshape(-1, 4), velocity[:, :2]


def sample_results(sample_token: str, pred: Mapping[str, Any], global_from_ego: Any) -> list[dict[str, Any]]:
    """The submission records of one sample's predictions.

    Args:
        sample_token: The nuScenes sample token.
        pred: ``{"boxes" [K, 9] ego-frame, "scores" [K], "labels" [K], "attributes"? [K] (-1 none)}``
            (tensors or arrays), as the reference stack's ``predict`` returns.
        global_from_ego: The sample's ``[4, 4]`` ego pose.

    Raises:
        DataFormatError: Naming the sample and the field at fault.
    """
    where = f"predictions of sample {sample_token!r}"
    boxes, scores, labels, attrs = _checked_prediction(pred, where)
    pose = _checked_pose(global_from_ego, f"ego pose of sample {sample_token!r}")
    translation, rotation, velocity = to_global(boxes, pose)
    return [
        {
            "sample_token": sample_token,
            "translation": translation[k].tolist(),
            "size": boxes[k, 3:6].tolist(),
            "rotation": rotation[k].tolist(),
            "velocity": velocity[k].tolist(),
            "detection_name": DETECTION_CLASSES[int(labels[k])],
            "detection_score": float(scores[k]),
            "attribute_name": ATTRIBUTES[int(attrs[k])] if attrs[k] >= 0 else "",
        }
        for k in range(len(boxes))
    ]


class NuScenesSubmission:
    """Collects predictions sample by sample and writes the nuScenes submission file.

    Args:
        poses: ``sample_token -> global_from_ego [4, 4]`` of every sample that may be added.
        meta: The file's ``meta`` (default :data:`CAMERA_ONLY_META`).

    Example:
        >>> sub = NuScenesSubmission({"s0": np.eye(4)})
        >>> sub.add("s0", {"boxes": np.array([[5.0, 0, 0, 2, 4, 1.5, 0, 0, 0]]),
        ...                "scores": np.array([0.9]), "labels": np.array([0])})
        >>> sub.to_dict()["results"]["s0"][0]["translation"], len(sub)
        ([5.0, 0.0, 0.0], 1)
    """

    def __init__(self, poses: Mapping[str, Any], meta: Mapping[str, bool] | None = None) -> None:
        self.poses = dict(poses)
        self.meta = dict(CAMERA_ONLY_META if meta is None else meta)
        unknown = set(self.meta) - set(CAMERA_ONLY_META)
        if unknown or not all(isinstance(v, bool) for v in self.meta.values()):
            raise DataFormatError(
                f"Expected `meta` to map {sorted(CAMERA_ONLY_META)} to booleans, got {self.meta!r}"
            )
        self.results: dict[str, list[dict[str, Any]]] = {}

    @classmethod
    def from_records(cls, records: Iterable[Any], meta: Mapping[str, bool] | None = None) -> NuScenesSubmission:
        """From the :class:`~mta_plugin.data.nuscenes_reader.SampleRecord` s of the evaluated set.

        Raises:
            DataFormatError: If a record carries no ``global_from_ego`` pose.
        """
        poses = {}
        for record in records:
            if record.global_from_ego is None:
                raise DataFormatError(
                    f"Expected sample record {record.token!r} to carry its `global_from_ego` pose "
                    "(records read by NuScenesReader do), got None"
                )
            poses[record.token] = record.global_from_ego
        return cls(poses, meta)

    def __len__(self) -> int:
        return len(self.results)

    def add(self, sample_token: str, pred: Mapping[str, Any]) -> None:
        """Add one sample's predictions (refusing unknown and repeated samples)."""
        if sample_token not in self.poses:
            raise DataFormatError(
                f"Expected predictions for a sample of the evaluated set, got unknown sample_token {sample_token!r}"
            )
        if sample_token in self.results:
            raise DataFormatError(
                f"Expected each sample once, got sample_token {sample_token!r} twice (a repeating loader?)"
            )
        self.results[sample_token] = sample_results(sample_token, detections_of(pred), self.poses[sample_token])

    def to_dict(self) -> dict[str, Any]:
        """``{"meta": ..., "results": ...}`` as the devkit reads it."""
        return {"meta": dict(self.meta), "results": self.results}

    def write(self, path: str | os.PathLike[str], require_all: bool = True) -> Path:
        """Write the file atomically.

        Args:
            path: Target JSON file.
            require_all: Refuse a file that lacks a sample of ``poses`` (the devkit refuses it:
                its prediction and ground-truth sample sets must be equal).

        Raises:
            DataFormatError: If ``require_all`` and some samples have no predictions.
        """
        missing = [token for token in self.poses if token not in self.results]
        if require_all and missing:
            raise DataFormatError(
                f"Expected predictions for all {len(self.poses)} samples, got none for {len(missing)} "
                f"(first: {missing[0]!r}); the devkit refuses such a file. HINT: evaluate the whole split "
                "(no `limit_*_batches`)"
            )
        path = Path(path)
        atomic_write_json(path, self.to_dict(), strict=True)
        return path

