"""Turn nuScenes tables into per-sample records: six cameras and ego-frame boxes.

For each key-frame sample the reader

* picks the reference sensor ``LIDAR_TOP`` (``CAM_FRONT`` when a sample has no lidar) and
  uses *its* ego pose as the sample's ego frame;
* moves every annotation from the global frame into that ego frame (centre, heading, and the
  velocity estimated like nuscenes-devkit's ``NuScenes.box_velocity``: a centred difference
  of the previous and next annotation of the same instance, one-sided at the ends, NaN when the
  time gap exceeds 1.5 s (3 s for a centred difference) or the instance has a single
  annotation; NaN velocities become 0 as in mmdet3d's converters);
* maps categories to detection classes with :data:`mta_plugin.boxes.CATEGORY_TO_DETECTION`
  and drops (and counts) the other categories;
* builds ``camera -> ego`` of each camera through the full chain
  ``ego_ref <- global <- ego_cam <- camera``, so camera time stamps that differ from the
  reference sensor's are handled as the devkit does.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mta_plugin.boxes import ATTRIBUTES, CATEGORY_TO_DETECTION, DETECTION_CLASSES
from mta_plugin.data.cameras import CAMERA_NAMES, LIDAR_NAME
from mta_plugin.data.geometry import (
    invert_pose,
    pose_matrix,
    quaternion_to_matrix,
    yaw_of_matrix,
)
from mta_plugin.data.nuscenes_tables import NuScenesTables
from mta_plugin.errors import DataFormatError

MAX_VELOCITY_TIME_DIFF = 1.5
"""Seconds; nuscenes-devkit's default ``max_time_diff`` of ``box_velocity``."""

_ATTRIBUTE_INDEX = {name: i for i, name in enumerate(ATTRIBUTES)}
_CLASS_INDEX = {name: i for i, name in enumerate(DETECTION_CLASSES)}


def weather_of(description: str) -> str:
    """``"rainy"`` if the scene description mentions rain, else ``"sunny"``.

    Example:
        >>> weather_of("Rain, night, parked cars"), weather_of("Big street, peds")
        ('rainy', 'sunny')
    """
    return "rainy" if "rain" in description.lower() else "sunny"


def time_of_day_of(description: str) -> str:
    """``"night"`` if the scene description mentions night, else ``"day"``.

    Example:
        >>> time_of_day_of("Night, big street"), time_of_day_of("Rain, bus stop")
        ('night', 'day')
    """
    return "night" if "night" in description.lower() else "day"


@dataclass(frozen=True)
class CameraRecord:
    """One camera image of a sample.

    Attributes:
        channel: nuScenes channel, e.g. ``"CAM_FRONT"``.
        path: Absolute path of the image file.
        width: Image width in pixels as stored.
        height: Image height in pixels as stored.
        intrinsic: ``[3, 3]`` camera matrix for the stored image size.
        cam2ego: ``[4, 4]`` transform from the camera frame to the sample's ego frame.
    """

    channel: str
    path: Path
    width: int
    height: int
    intrinsic: np.ndarray
    cam2ego: np.ndarray


@dataclass(frozen=True)
class SampleRecord:
    """One key-frame sample with its cameras and its detection-class objects.

    Box arrays are float64 and follow :mod:`mta_plugin.boxes`:
    ``(x, y, z, w, l, h, yaw, vx, vy)`` in the ego frame of the reference sensor, whose
    ``global_from_ego`` ``[4, 4]`` pose is kept (``None`` only in records built by hand), so
    writers of global-frame files (the nuScenes submission format) can invert the reading.
    """

    token: str
    timestamp: int
    scene_token: str
    scene_name: str
    description: str
    location: str
    cameras: tuple[CameraRecord, ...]
    boxes: np.ndarray
    labels: np.ndarray
    attributes: np.ndarray
    num_lidar_pts: np.ndarray
    num_radar_pts: np.ndarray
    ann_tokens: tuple[str, ...]
    global_from_ego: np.ndarray | None = None

    @property
    def weather(self) -> str:
        """``"rainy"`` or ``"sunny"`` from the scene description."""
        return weather_of(self.description)

    @property
    def time_of_day(self) -> str:
        """``"night"`` or ``"day"`` from the scene description."""
        return time_of_day_of(self.description)

    @property
    def num_objects(self) -> int:
        """Number of detection-class objects."""
        return len(self.ann_tokens)


@dataclass
class ReadReport:
    """What the reader skipped, for logging.

    Attributes:
        num_samples: Samples read.
        num_objects: Annotations kept (detection classes).
        dropped_categories: Annotations dropped per non-detection category name.
        zero_velocity_fallbacks: Annotations whose devkit velocity was NaN (set to 0).
    """

    num_samples: int = 0
    num_objects: int = 0
    dropped_categories: collections.Counter[str] = field(default_factory=collections.Counter)
    zero_velocity_fallbacks: int = 0

    @property
    def num_dropped(self) -> int:
        """Total annotations dropped for their category."""
        return sum(self.dropped_categories.values())


class NuScenesReader:
    """Per-sample records from the tables of one nuScenes version folder.

    Args:
        tables: Loaded tables (see :class:`~mta_plugin.data.nuscenes_tables.NuScenesTables`).

    Example:
        >>> reader = NuScenesReader(NuScenesTables("data/nuscenes", "v1.0-mini"))  # doctest: +SKIP
        >>> samples, report = reader.read(["scene-0061"])  # doctest: +SKIP
    """

    def __init__(self, tables: NuScenesTables) -> None:
        self.tables = tables
        self._channel_of_calib = {
            calib["token"]: tables.get(
                "sensor", calib["sensor_token"], f"calibrated_sensor {calib['token']!r}"
            )["channel"]
            for calib in tables["calibrated_sensor"]
        }
        self._key_frames = self._index_key_frames()
        self._annotations = self._index_annotations()

    def _index_key_frames(self) -> dict[str, dict[str, dict[str, Any]]]:
        """sample token -> channel -> key-frame sample_data (the devkit's ``sample['data']``)."""
        out: dict[str, dict[str, dict[str, Any]]] = collections.defaultdict(dict)
        for record in self.tables["sample_data"]:
            if not record["is_key_frame"]:
                continue
            channel = self._channel_of_calib.get(record["calibrated_sensor_token"])
            if channel is None:  # raises, naming the dangling token
                self.tables.get(
                    "calibrated_sensor",
                    record["calibrated_sensor_token"],
                    f"sample_data {record['token']!r}",
                )
            out[record["sample_token"]][channel] = record
        return out

    def _index_annotations(self) -> dict[str, list[dict[str, Any]]]:
        out: dict[str, list[dict[str, Any]]] = collections.defaultdict(list)
        for record in self.tables["sample_annotation"]:
            out[record["sample_token"]].append(record)
        return out

    def scene_names(self) -> list[str]:
        """Names of all scenes in the version folder, in table order."""
        return [scene["name"] for scene in self.tables["scene"]]

    def read(
        self, scene_names: Iterable[str] | None = None
    ) -> tuple[list[SampleRecord], ReadReport]:
        """Read the samples of the named scenes (all scenes when ``None``), in scene order.

        Raises:
            DataFormatError: If a sample lacks a camera, a reference sensor, or a record
                points to a token that does not exist.
        """
        wanted = None if scene_names is None else set(scene_names)
        report = ReadReport()
        samples: list[SampleRecord] = []
        for scene in self.tables["scene"]:
            if wanted is not None and scene["name"] not in wanted:
                continue
            for sample in self._scene_samples(scene):
                samples.append(self._read_sample(sample, scene, report))
        report.num_samples = len(samples)
        return samples, report

    def _scene_samples(self, scene: dict[str, Any]) -> list[dict[str, Any]]:
        """The samples of a scene following the ``next`` chain from ``first_sample_token``."""
        out: list[dict[str, Any]] = []
        token = scene["first_sample_token"]
        seen: set[str] = set()
        while token:
            if token in seen:
                raise DataFormatError(
                    f"Expected the `next` chain of scene {scene['name']!r} in "
                    f"`{self.tables.path_of('sample')}` to end, got a cycle at {token!r}"
                )
            seen.add(token)
            sample = self.tables.get("sample", token, f"scene {scene['name']!r}")
            out.append(sample)
            token = sample["next"]
        return out

    def _reference_pose(self, sample: dict[str, Any]) -> np.ndarray:
        """global_from_ego of the sample's reference sensor (LIDAR_TOP, else CAM_FRONT)."""
        frames = self._key_frames.get(sample["token"], {})
        record = frames.get(LIDAR_NAME) or frames.get(CAMERA_NAMES[0])
        if record is None:
            raise DataFormatError(
                f"Expected sample {sample['token']!r} to have a key-frame `{LIDAR_NAME}` or "
                f"`{CAMERA_NAMES[0]}` record in `{self.tables.path_of('sample_data')}`, got "
                f"channels {sorted(frames)}"
            )
        pose = self.tables.get(
            "ego_pose", record["ego_pose_token"], f"sample_data {record['token']!r}"
        )
        return pose_matrix(pose["rotation"], pose["translation"])

    def _read_sample(
        self, sample: dict[str, Any], scene: dict[str, Any], report: ReadReport
    ) -> SampleRecord:
        global_from_ego = self._reference_pose(sample)
        ego_from_global = invert_pose(global_from_ego)
        cameras = tuple(self._camera(sample, channel, ego_from_global) for channel in CAMERA_NAMES)
        kept, names, attrs = [], [], []
        for ann in self._annotations.get(sample["token"], []):
            category = self._category_of(ann)
            detection = CATEGORY_TO_DETECTION.get(category)
            if detection is None:
                report.dropped_categories[category] += 1
                continue
            kept.append(ann)
            names.append(detection)
            attrs.append(self._attribute_of(ann))
        boxes = self._ego_boxes(kept, ego_from_global, report)
        self._check_finite_boxes(sample, kept, boxes)
        report.num_objects += len(kept)
        log = self.tables.get("log", scene["log_token"], f"scene {scene['name']!r}")
        return SampleRecord(
            token=sample["token"],
            timestamp=int(sample["timestamp"]),
            scene_token=scene["token"],
            scene_name=scene["name"],
            description=scene["description"],
            location=log["location"],
            cameras=cameras,
            boxes=boxes,
            labels=np.array([_CLASS_INDEX[n] for n in names], dtype=np.int64),
            attributes=np.array(attrs, dtype=np.int64),
            num_lidar_pts=np.array([a["num_lidar_pts"] for a in kept], dtype=np.int64),
            num_radar_pts=np.array([a["num_radar_pts"] for a in kept], dtype=np.int64),
            ann_tokens=tuple(a["token"] for a in kept),
            global_from_ego=global_from_ego,
        )

    def _check_finite_boxes(
        self, sample: dict[str, Any], anns: Sequence[dict[str, Any]], boxes: np.ndarray
    ) -> None:
        """Raise naming the sample and annotation when a box is NaN/inf (e.g. a zero quaternion)."""
        bad = np.flatnonzero(~np.isfinite(boxes).all(axis=1))
        if bad.size:
            ann = anns[int(bad[0])]
            raise DataFormatError(
                f"Expected finite ego-frame boxes for sample {sample['token']!r}, got "
                f"{bad.size} non-finite box(es), the first from sample_annotation {ann['token']!r} "
                f"(translation {ann['translation']}, size {ann['size']}, rotation {ann['rotation']}) in "
                f"`{self.tables.path_of('sample_annotation')}`; a zero quaternion or a broken ego pose?"
            )

    def _camera(
        self, sample: dict[str, Any], channel: str, ego_from_global: np.ndarray
    ) -> CameraRecord:
        record = self._key_frames.get(sample["token"], {}).get(channel)
        if record is None:
            raise DataFormatError(
                f"Expected sample {sample['token']!r} to have a key-frame `{channel}` image in "
                f"`{self.tables.path_of('sample_data')}`, got none"
            )
        referrer = f"sample_data {record['token']!r}"
        calib = self.tables.get("calibrated_sensor", record["calibrated_sensor_token"], referrer)
        if len(calib["camera_intrinsic"]) != 3:
            raise DataFormatError(
                f"Expected `camera_intrinsic` of calibrated_sensor {calib['token']!r} in "
                f"`{self.tables.path_of('calibrated_sensor')}` to be a 3x3 matrix for camera "
                f"{channel}, got {calib['camera_intrinsic']!r}"
            )
        pose = self.tables.get("ego_pose", record["ego_pose_token"], referrer)
        cam2ego = (
            ego_from_global
            @ pose_matrix(pose["rotation"], pose["translation"])
            @ pose_matrix(calib["rotation"], calib["translation"])
        )
        return CameraRecord(
            channel=channel,
            path=self.tables.root / record["filename"],
            width=record["width"],
            height=record["height"],
            intrinsic=np.asarray(calib["camera_intrinsic"], dtype=np.float64),
            cam2ego=cam2ego,
        )

    def _category_of(self, ann: dict[str, Any]) -> str:
        referrer = f"sample_annotation {ann['token']!r}"
        instance = self.tables.get("instance", ann["instance_token"], referrer)
        category = self.tables.get(
            "category", instance["category_token"], f"instance {instance['token']!r}"
        )
        return category["name"]

    def _attribute_of(self, ann: dict[str, Any]) -> int:
        """Index into ATTRIBUTES of the first known attribute (mmdet3d's choice), -1 if none."""
        for token in ann["attribute_tokens"]:
            name = self.tables.get("attribute", token, f"sample_annotation {ann['token']!r}")[
                "name"
            ]
            if name in _ATTRIBUTE_INDEX:
                return _ATTRIBUTE_INDEX[name]
        return -1

    def _ego_boxes(
        self, anns: Sequence[dict[str, Any]], ego_from_global: np.ndarray, report: ReadReport
    ) -> np.ndarray:
        if not anns:
            return np.zeros((0, 9), dtype=np.float64)
        rot = ego_from_global[:3, :3]
        centres = np.array([a["translation"] for a in anns], dtype=np.float64)
        box_rots = np.stack([quaternion_to_matrix(a["rotation"]) for a in anns])
        velocities = np.stack([self.box_velocity(a) for a in anns])
        nan = np.isnan(velocities).any(axis=1)
        report.zero_velocity_fallbacks += int(nan.sum())
        velocities[nan] = 0.0
        out = np.empty((len(anns), 9), dtype=np.float64)
        out[:, :3] = centres @ rot.T + ego_from_global[:3, 3]
        out[:, 3:6] = np.array([a["size"] for a in anns], dtype=np.float64)
        out[:, 6] = yaw_of_matrix(rot[None] @ box_rots)
        out[:, 7:9] = (velocities @ rot.T)[:, :2]
        return out

    def box_velocity(
        self, ann: dict[str, Any], max_time_diff: float = MAX_VELOCITY_TIME_DIFF
    ) -> np.ndarray:
        """Global-frame velocity ``[3]`` of an annotation, as nuscenes-devkit computes it.

        Returns NaNs when the instance has a single annotation or the time gap is too long.
        """
        has_prev, has_next = bool(ann["prev"]), bool(ann["next"])
        if not has_prev and not has_next:
            return np.full(3, np.nan)
        referrer = f"sample_annotation {ann['token']!r}"
        first = self.tables.get("sample_annotation", ann["prev"], referrer) if has_prev else ann
        last = self.tables.get("sample_annotation", ann["next"], referrer) if has_next else ann
        t_first = 1e-6 * self.tables.get("sample", first["sample_token"], referrer)["timestamp"]
        t_last = 1e-6 * self.tables.get("sample", last["sample_token"], referrer)["timestamp"]
        time_diff = t_last - t_first
        if has_prev and has_next:
            max_time_diff *= 2.0
        if time_diff > max_time_diff or not math.isfinite(time_diff) or time_diff <= 0:
            return np.full(3, np.nan)
        return (np.asarray(last["translation"]) - np.asarray(first["translation"])) / time_diff
