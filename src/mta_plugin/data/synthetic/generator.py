"""Write a synthetic dataset in the real nuScenes + TOD3Cap formats.

Layout written under ``root`` (the same as a real nuScenes download plus TOD3Cap's captions)::

    root/
      <version>/scene.json sample.json sample_data.json sample_annotation.json instance.json
                category.json attribute.json visibility.json sensor.json
                calibrated_sensor.json ego_pose.json log.json map.json
      samples/CAM_FRONT/<log>__CAM_FRONT__<timestamp>.jpg   (and the 5 other cameras)
      maps/<map token>.png                                  (one semantic prior per location)
      final_caption_bbox_token.json
      splits.json

It is a complete nuScenes v1.0 database: nuscenes-devkit's ``NuScenes(version, root)`` opens
it, and its ``DetectionEval`` scores a submission file on it. To make that work:

* scenes are named after the official split the devkit knows (see
  :mod:`~mta_plugin.data.synthetic.official_scenes`): the k-th synthetic ``val`` scene is the
  k-th official ``val`` scene name (``mini_val`` for a ``*mini`` version), likewise for
  ``train``, so the devkit's ``eval_set="val"`` is exactly the synthetic ``val`` split;
* the map masks are coarse (:data:`~mta_plugin.data.synthetic.maps.MAP_RESOLUTION` m per
  pixel; open with ``map_resolution=`` that value for map lookups);
* no ``static_object.bicycle_rack`` annotation is drawn, so the devkit's bike-rack filter
  (which this package's metric does not apply) removes nothing.

Each sample also has a ``LIDAR_TOP`` sample_data record (the reference sensor whose ego pose
defines the sample's ego frame) whose ``.pcd.bin`` file is *not* written: nothing in this
package or in the devkit's detection evaluation reads point clouds. ``lidarseg`` and
``panoptic`` tables are not written (the devkit treats them as optional).

The whole dataset is built in a temporary folder next to ``root`` and renamed onto ``root``
at the end, so a failed or interrupted run leaves no half-written dataset.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from mta_plugin._fileio import atomic_write_json, fsync_tree, make_dirs, make_staging_dir
from mta_plugin.boxes import ATTRIBUTES
from mta_plugin.data.cameras import (
    CAMERA_RIG,
    LIDAR_NAME,
    LIDAR_TRANSLATION,
    LIDAR_YAW,
)
from mta_plugin.data.captions import DEFAULT_CAPTIONS_FILE, FINAL_CAPTION_FIELD
from mta_plugin.data.geometry import yaw_quaternion
from mta_plugin.data.splits import DEFAULT_SPLITS_FILE
from mta_plugin.data.synthetic.captions import object_captions
from mta_plugin.data.synthetic.maps import map_table
from mta_plugin.data.synthetic.official_scenes import devkit_splits_of, official_scene_names
from mta_plugin.data.synthetic.paint import PAINTS, TRIM_HEIGHT, draw_paints, painted_kinds, trim_colour
from mta_plugin.data.synthetic.render import CLASS_COLOURS, render_camera
from mta_plugin.data.synthetic.scenes import ALL_CATEGORIES, Scene, sample_scene
from mta_plugin.errors import MTAConfigError

VISIBILITY_LEVELS = ("v0-40", "v40-60", "v60-80", "v80-100")


@dataclass(frozen=True)
class SyntheticAnnotation:
    """Ground truth of one written ``sample_annotation``, for tests and demos.

    Attributes:
        token: The annotation token.
        sample_token: Its sample.
        category: nuScenes category name.
        detection: Detection class, or ``None`` for ignored categories.
        box: Decoded ego-frame box ``[9]`` (computed by the generator, not read back).
        attribute: Attribute name or ``None``.
        num_lidar_pts: Lidar points written.
        num_radar_pts: Radar points written.
        captions: The TOD3Cap record written (``None`` when dropped on purpose); it may lack
            ``final_caption`` when ``missing_caption_fraction`` removed it.
        paint: The object's paint colour (``paint=True``), else ``None``.
    """

    token: str
    sample_token: str
    category: str
    detection: str | None
    box: np.ndarray
    attribute: str | None
    num_lidar_pts: int
    num_radar_pts: int
    captions: dict[str, str] | None
    paint: str | None = None


@dataclass(frozen=True)
class SyntheticDatasetInfo:
    """What :func:`generate_synthetic_dataset` wrote."""

    root: Path
    version: str
    splits: dict[str, list[str]]
    scene_conditions: dict[str, tuple[str, str]]
    num_samples: int
    num_images: int
    annotations: dict[str, SyntheticAnnotation]
    seconds: float


def _check_args(
    num_scenes: Any,
    samples_per_scene: Any,
    image_size: Any,
    seed: Any,
    image_format: Any,
    fractions: Mapping[str, Any],
    objects_per_scene: Any,
) -> tuple[int, int]:
    """Validate everything before anything is written; return the image size as ints."""
    for name, value in (("num_scenes", num_scenes), ("samples_per_scene", samples_per_scene)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise MTAConfigError(f"Expected `{name}` to be a positive integer, got {value!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise MTAConfigError(f"Expected `seed` to be a non-negative integer, got {seed!r}")
    if (
        not isinstance(image_size, Sequence)
        or len(image_size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 16 for v in image_size)
    ):
        raise MTAConfigError(
            f"Expected `image_size` to be (width, height), two integers >= 16, got {image_size!r}"
        )
    if image_format not in ("jpg", "png"):
        raise MTAConfigError(f"Expected `image_format` to be 'jpg' or 'png', got {image_format!r}")
    for name, value in fractions.items():
        if not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
            raise MTAConfigError(f"Expected `{name}` to be a number in [0, 1], got {value!r}")
    if (
        not isinstance(objects_per_scene, Sequence)
        or len(objects_per_scene) != 2
        or not all(isinstance(v, int) for v in objects_per_scene)
        or not 0 <= objects_per_scene[0] <= objects_per_scene[1]
    ):
        raise MTAConfigError(
            f"Expected `objects_per_scene` to be (low, high) integers with 0 <= low <= high, "
            f"got {objects_per_scene!r}"
        )
    return int(image_size[0]), int(image_size[1])


def _conditions(
    rng: np.random.Generator, num_scenes: int, rain_fraction: float, night_fraction: float
) -> list[tuple[str, str]]:
    """Exactly round(fraction * num_scenes) rainy and night scenes, at random positions."""
    rainy = set(rng.permutation(num_scenes)[: round(rain_fraction * num_scenes)].tolist())
    night = set(rng.permutation(num_scenes)[: round(night_fraction * num_scenes)].tolist())
    return [
        ("rainy" if i in rainy else "sunny", "night" if i in night else "day")
        for i in range(num_scenes)
    ]


def _val_indices(
    rng: np.random.Generator, conditions: list[tuple[str, str]], val_fraction: float
) -> set[int]:
    """Scenes of the val split, stratified by (weather, time of day): val has night and rain."""
    count = len(conditions)
    val: set[int] = set()
    for group in sorted(set(conditions)):
        members = [i for i, c in enumerate(conditions) if c == group]
        chosen = rng.permutation(members)[: round(val_fraction * len(members))]
        val.update(int(i) for i in chosen)
    if val_fraction > 0 and not val and count >= 2:
        val.add(count - 1)
    if len(val) == count and count >= 2:
        val.discard(min(val))
    return val


def _scene_names(version: str, num_scenes: int, val: set[int]) -> list[str]:
    """Official scene names: the k-th train (val) scene gets the k-th official train (val) name.

    Raises:
        MTAConfigError: If a split has more scenes than the official split of ``version``.
    """
    pools = {}
    for ours, theirs in zip(("train", "val"), devkit_splits_of(version), strict=True):
        pools[ours] = official_scene_names(theirs)
        wanted = sum((i in val) == (ours == "val") for i in range(num_scenes))
        if wanted > len(pools[ours]):
            raise MTAConfigError(
                f"Expected at most {len(pools[ours])} {ours} scenes for version {version!r} (the "
                f"official {theirs!r} split the scenes are named after), got {wanted}. HINT: use "
                f"fewer scenes, another `val_fraction`, or version 'v1.0-trainval' (700 train, "
                f"150 val scenes)"
            )
    names, used = [], {"train": 0, "val": 0}
    for i in range(num_scenes):
        split = "val" if i in val else "train"
        names.append(pools[split][used[split]])
        used[split] += 1
    return names


class _Tokens:
    """Deterministic 32-hex-character tokens (md5 of the seed and a path of names)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def __call__(self, *parts: object) -> str:
        key = "/".join(str(p) for p in (self.seed, *parts))
        return hashlib.md5(key.encode("utf-8")).hexdigest()


def _static_tables(tok: _Tokens) -> dict[str, list[dict[str, Any]]]:
    """category, attribute, visibility and sensor tables."""
    return {
        "category": [
            {"token": tok("category", name), "name": name, "description": f"nuScenes {name}"}
            for name in ALL_CATEGORIES
        ],
        "attribute": [
            {"token": tok("attribute", name), "name": name, "description": f"Object is {name}"}
            for name in ATTRIBUTES
        ],
        "visibility": [
            {"token": str(i + 1), "level": level, "description": f"visibility of {level}%"}
            for i, level in enumerate(VISIBILITY_LEVELS)
        ],
        "sensor": [
            {"token": tok("sensor", cam.name), "channel": cam.name, "modality": "camera"}
            for cam in CAMERA_RIG
        ]
        + [{"token": tok("sensor", LIDAR_NAME), "channel": LIDAR_NAME, "modality": "lidar"}],
    }


class _DatasetWriter:
    """Accumulates the tables, writes the images of each scene as it goes."""

    def __init__(
        self, folder: Path, tok: _Tokens, image_size: tuple[int, int], image_format: str
    ) -> None:
        self.folder = folder
        self.tok = tok
        self.image_size = image_size
        self.image_format = image_format
        self.tables: dict[str, list[dict[str, Any]]] = {
            name: []
            for name in (
                "scene",
                "sample",
                "sample_data",
                "sample_annotation",
                "instance",
                "calibrated_sensor",
                "ego_pose",
                "log",
            )
        }
        self.tables.update(_static_tables(tok))
        self.captions: dict[str, dict[str, str]] = {}
        self.trajectories: dict[str, list[list[tuple[float, float]]]] = {}
        self.annotations: dict[str, SyntheticAnnotation] = {}
        self.num_images = 0
        for cam in CAMERA_RIG:
            (folder / "samples" / cam.name).mkdir(parents=True, exist_ok=True)

    def add_scene(self, scene: Scene, caption_rng: np.random.Generator, missing: float) -> None:
        tok = self.tok
        started = time.gmtime(scene.start_time_us * 1e-6)
        logfile = "n015-" + time.strftime("%Y-%m-%d-%H-%M-%S", started) + "+0000"
        log_token = tok("log", scene.index)
        self.tables["log"].append(
            {
                "token": log_token,
                "logfile": logfile,
                "vehicle": "n015",
                "date_captured": time.strftime("%Y-%m-%d", started),
                "location": scene.location,
            }
        )
        calib = self._calibrations(scene)
        self.trajectories.setdefault(scene.location, []).append(
            [scene.ego_pose(k)[:2] for k in range(scene.num_samples)]
        )
        sample_tokens = [tok("sample", scene.index, k) for k in range(scene.num_samples)]
        self.tables["scene"].append(
            {
                "token": tok("scene", scene.index),
                "log_token": log_token,
                "nbr_samples": scene.num_samples,
                "first_sample_token": sample_tokens[0],
                "last_sample_token": sample_tokens[-1],
                "name": scene.name,
                "description": scene.description,
            }
        )
        for k, token in enumerate(sample_tokens):
            self.tables["sample"].append(
                {
                    "token": token,
                    "timestamp": scene.timestamp_of(k),
                    "prev": sample_tokens[k - 1] if k > 0 else "",
                    "next": sample_tokens[k + 1] if k + 1 < scene.num_samples else "",
                    "scene_token": tok("scene", scene.index),
                }
            )
            self._sample_data(scene, k, token, calib, logfile)
        self._annotations(scene, sample_tokens, caption_rng, missing)

    def _calibrations(self, scene: Scene) -> dict[str, str]:
        out = {}
        for cam in CAMERA_RIG:
            out[cam.name] = self.tok("calibrated_sensor", scene.index, cam.name)
            self.tables["calibrated_sensor"].append(
                {
                    "token": out[cam.name],
                    "sensor_token": self.tok("sensor", cam.name),
                    "translation": list(cam.translation),
                    "rotation": cam.rotation_quaternion(),
                    "camera_intrinsic": cam.intrinsic(self.image_size).tolist(),
                }
            )
        out[LIDAR_NAME] = self.tok("calibrated_sensor", scene.index, LIDAR_NAME)
        self.tables["calibrated_sensor"].append(
            {
                "token": out[LIDAR_NAME],
                "sensor_token": self.tok("sensor", LIDAR_NAME),
                "translation": list(LIDAR_TRANSLATION),
                "rotation": yaw_quaternion(LIDAR_YAW),
                "camera_intrinsic": [],
            }
        )
        return out

    def _sample_data(
        self, scene: Scene, k: int, sample_token: str, calib: dict[str, str], logfile: str
    ) -> None:
        ex, ey, eyaw = scene.ego_pose(k)
        timestamp = scene.timestamp_of(k)
        boxes = scene.ego_boxes(k)
        colours = [PAINTS[o.paint] if o.paint else CLASS_COLOURS[o.kind.detection or "ignored"] for o in scene.objects]
        trims = [trim_colour(o.kind.detection) if o.paint else None for o in scene.objects]
        gains = np.array([o.brightness for o in scene.objects])
        rng = np.random.default_rng([self.tok.seed, scene.index, k, 7])
        width, height = self.image_size
        for channel in [c.name for c in CAMERA_RIG] + [LIDAR_NAME]:
            token = self.tok("sample_data", scene.index, k, channel)
            pose_token = self.tok("ego_pose", scene.index, k, channel)
            self.tables["ego_pose"].append(
                {
                    "token": pose_token,
                    "timestamp": timestamp,
                    "rotation": yaw_quaternion(eyaw),
                    "translation": [ex, ey, 0.0],
                }
            )
            is_cam = channel != LIDAR_NAME
            ext = self.image_format if is_cam else "pcd.bin"
            filename = f"samples/{channel}/{logfile}__{channel}__{timestamp}.{ext}"
            self.tables["sample_data"].append(
                {
                    "token": token,
                    "sample_token": sample_token,
                    "ego_pose_token": pose_token,
                    "calibrated_sensor_token": calib[channel],
                    "timestamp": timestamp,
                    "fileformat": self.image_format if is_cam else "pcd",
                    "is_key_frame": True,
                    "height": height if is_cam else 0,
                    "width": width if is_cam else 0,
                    "filename": filename,
                    "prev": self.tok("sample_data", scene.index, k - 1, channel) if k > 0 else "",
                    "next": (
                        self.tok("sample_data", scene.index, k + 1, channel)
                        if k + 1 < scene.num_samples
                        else ""
                    ),
                }
            )
            if is_cam:
                cam = next(c for c in CAMERA_RIG if c.name == channel)
                pixels = render_camera(
                    boxes,
                    colours,
                    cam,
                    self.image_size,
                    scene.weather,
                    scene.time_of_day,
                    gains,
                    rng,
                    trims=trims,
                    trim_height=TRIM_HEIGHT,
                )
                self._save_image(pixels, self.folder / filename)

    def _save_image(self, pixels: np.ndarray, path: Path) -> None:
        image = Image.fromarray(pixels, mode="RGB")
        if self.image_format == "jpg":
            image.save(path, format="JPEG", quality=92)
        else:
            image.save(path, format="PNG", compress_level=1)
        self.num_images += 1

    def _annotations(
        self,
        scene: Scene,
        sample_tokens: list[str],
        caption_rng: np.random.Generator,
        missing: float,
    ) -> None:
        tok = self.tok
        boxes = [scene.ego_boxes(k) for k in range(scene.num_samples)]
        for i, obj in enumerate(scene.objects):
            ann = [tok("sample_annotation", scene.index, i, k) for k in range(scene.num_samples)]
            self.tables["instance"].append(
                {
                    "token": tok("instance", scene.index, i),
                    "category_token": tok("category", obj.kind.category),
                    "nbr_annotations": scene.num_samples,
                    "first_annotation_token": ann[0],
                    "last_annotation_token": ann[-1],
                }
            )
            for k in range(scene.num_samples):
                gx, gy = scene.object_pose(obj, k)
                self.tables["sample_annotation"].append(
                    {
                        "token": ann[k],
                        "sample_token": sample_tokens[k],
                        "instance_token": tok("instance", scene.index, i),
                        "visibility_token": str(int(scene.visibility[i, k])),
                        "attribute_tokens": [tok("attribute", obj.attribute)]
                        if obj.attribute
                        else [],
                        "translation": [gx, gy, obj.z],
                        "size": list(obj.size),
                        "rotation": yaw_quaternion(obj.yaw),
                        "prev": ann[k - 1] if k > 0 else "",
                        "next": ann[k + 1] if k + 1 < scene.num_samples else "",
                        "num_lidar_pts": int(scene.num_lidar_pts[i, k]),
                        "num_radar_pts": int(scene.num_radar_pts[i, k]),
                    }
                )
                record: dict[str, str] | None = object_captions(obj, boxes[k][i])
                if missing > 0 and caption_rng.random() < missing:
                    # Mimic the released TOD3Cap file: no record, or one without final_caption.
                    if caption_rng.random() < 0.5:
                        record = None
                    else:
                        record = {key: v for key, v in record.items() if key != FINAL_CAPTION_FIELD}
                if record is not None:
                    self.captions[ann[k]] = record
                self.annotations[ann[k]] = SyntheticAnnotation(
                    token=ann[k],
                    sample_token=sample_tokens[k],
                    category=obj.kind.category,
                    detection=obj.kind.detection,
                    box=boxes[k][i].copy(),
                    attribute=obj.attribute,
                    num_lidar_pts=int(scene.num_lidar_pts[i, k]),
                    num_radar_pts=int(scene.num_radar_pts[i, k]),
                    captions=record,
                    paint=obj.paint,
                )

    def write_tables(self, version: str) -> None:
        self.tables["map"] = map_table(self.folder, self.tables["log"], self.trajectories, self.tok)
        for name, records in self.tables.items():
            atomic_write_json(self.folder / version / f"{name}.json", records, strict=True, indent=1)


def _install(tmp: Path, root: Path, overwrite: bool) -> None:
    """Move the finished dataset folder onto ``root``."""
    if root.exists() and any(root.iterdir()):
        trash = make_staging_dir(root.parent, f"{root.name}.old")
        os.replace(root, trash / root.name)
        os.replace(tmp, root)
        shutil.rmtree(trash, ignore_errors=True)
        return
    if root.exists():
        root.rmdir()
    os.replace(tmp, root)


def generate_synthetic_dataset(
    root: str | os.PathLike[str],
    num_scenes: int = 40,
    samples_per_scene: int = 4,
    image_size: Sequence[int] = (160, 90),
    seed: int = 0,
    *,
    version: str = "v1.0-trainval",
    objects_per_scene: Sequence[int] = (6, 14),
    rain_fraction: float = 0.25,
    night_fraction: float = 0.2,
    val_fraction: float = 0.2,
    missing_caption_fraction: float = 0.0,
    image_format: str = "jpg",
    captions_file: str = DEFAULT_CAPTIONS_FILE,
    splits_file: str = DEFAULT_SPLITS_FILE,
    class_frequencies: Mapping[str, float] | None = None,
    paint: bool = False,
    overwrite: bool = False,
) -> SyntheticDatasetInfo:
    """Write a synthetic nuScenes + TOD3Cap dataset to ``root``; deterministic given ``seed``.

    Args:
        root: Target folder; must be absent or empty unless ``overwrite``.
        num_scenes: Scenes to write.
        samples_per_scene: Key frames per scene, 0.5 s apart.
        image_size: ``(width, height)`` of the camera images.
        seed: Seed of all randomness (same seed, same files).
        version: Name of the version folder.
        objects_per_scene: ``(low, high)`` objects per scene (inclusive; fewer if crowded).
        rain_fraction: Share of rainy scenes (exact, rounded).
        night_fraction: Share of night scenes (exact, rounded).
        val_fraction: Share of scenes in the ``val`` split, stratified by condition. Scenes
            are named after the official split of ``version`` (at most 700 train and 150 val
            scenes; 8 and 2 for a version ending in ``mini``).
        missing_caption_fraction: Share of annotations whose caption record is dropped or
            lacks ``final_caption`` (half each), like gaps in the released TOD3Cap file.
        image_format: ``"jpg"`` (like nuScenes) or ``"png"`` (lossless).
        captions_file: Name of the captions file under ``root``.
        splits_file: Name of the split file under ``root``.
        class_frequencies: Share of each detection class and ``"ignored"``.
        paint: The painted variant (:mod:`~mta_plugin.data.synthetic.paint`): every object gets a paint colour
            drawn independently of everything else, rendered on its faces instead of its class colour and named
            in its captions; truck and construction vehicle share one size and motion and differ only by the
            trim along the bottom of their sides. The paints come from a random stream of their own, so they
            change none of the scenes' own draws.
        overwrite: Replace a non-empty ``root``.

    Returns:
        What was written, including the generator's own ego-frame ground truth.

    Raises:
        MTAConfigError: For a bad argument, more scenes than the official split has names
            for, or a non-empty ``root`` without ``overwrite``.

    Example:
        >>> import tempfile, pathlib
        >>> root = pathlib.Path(tempfile.mkdtemp()) / "demo"
        >>> info = generate_synthetic_dataset(root, num_scenes=2, samples_per_scene=2,
        ...                                   image_size=(64, 36))
        >>> info.num_samples, info.num_images
        (4, 24)
    """
    start = time.perf_counter()
    width, height = _check_args(
        num_scenes,
        samples_per_scene,
        image_size,
        seed,
        image_format,
        {
            "rain_fraction": rain_fraction,
            "night_fraction": night_fraction,
            "val_fraction": val_fraction,
            "missing_caption_fraction": missing_caption_fraction,
        },
        objects_per_scene,
    )
    if not isinstance(paint, bool):
        raise MTAConfigError(f"Expected `paint` to be true or false, got {paint!r}")
    root = Path(root)
    if root.exists() and (not root.is_dir() or (any(root.iterdir()) and not overwrite)):
        raise MTAConfigError(
            f"Expected `root` ({root}) to be absent or an empty folder, got existing content "
            f"(pass overwrite=True to replace it)"
        )
    make_dirs(root.parent)
    tmp = make_staging_dir(root.parent, root.name)  # not mkdtemp: the folder stays, with umask modes
    try:
        info = _write(
            tmp,
            seed,
            num_scenes,
            samples_per_scene,
            (width, height),
            version,
            objects_per_scene,
            rain_fraction,
            night_fraction,
            val_fraction,
            missing_caption_fraction,
            image_format,
            captions_file,
            splits_file,
            dict(class_frequencies) if class_frequencies else None,
            paint,
        )
        fsync_tree(tmp)  # images are written plainly inside the staging folder
        _install(tmp, root, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return SyntheticDatasetInfo(root=root, seconds=time.perf_counter() - start, **info)


def _write(
    folder: Path,
    seed: int,
    num_scenes: int,
    samples_per_scene: int,
    image_size: tuple[int, int],
    version: str,
    objects_per_scene: Sequence[int],
    rain_fraction: float,
    night_fraction: float,
    val_fraction: float,
    missing: float,
    image_format: str,
    captions_file: str,
    splits_file: str,
    class_frequencies: dict[str, float] | None,
    paint: bool = False,
) -> dict[str, Any]:
    tok = _Tokens(seed)
    writer = _DatasetWriter(folder, tok, image_size, image_format)
    conditions = _conditions(
        np.random.default_rng([seed, 1]), num_scenes, rain_fraction, night_fraction
    )
    caption_rng = np.random.default_rng([seed, 2])
    val = _val_indices(np.random.default_rng([seed, 3]), conditions, val_fraction)
    names = _scene_names(version, num_scenes, val)
    kinds = painted_kinds() if paint else None
    for index in range(num_scenes):
        rng = np.random.default_rng([seed, 1000 + index])
        count = int(rng.integers(objects_per_scene[0], objects_per_scene[1] + 1))
        scene = sample_scene(
            rng,
            index,
            samples_per_scene,
            count,
            *conditions[index],
            class_frequencies=class_frequencies,
            kinds=kinds,
        )
        if paint:  # a stream of its own: the colour is independent of class, place and motion
            colours = draw_paints(seed, index, len(scene.objects))
            objects = tuple(dataclasses.replace(o, paint=c) for o, c in zip(scene.objects, colours, strict=True))
            scene = dataclasses.replace(scene, objects=objects)
        writer.add_scene(dataclasses.replace(scene, name=names[index]), caption_rng, missing)
    writer.write_tables(version)
    splits = {
        "train": [n for i, n in enumerate(names) if i not in val],
        "val": [n for i, n in enumerate(names) if i in val],
    }
    atomic_write_json(folder / captions_file, writer.captions, strict=True, indent=1)
    atomic_write_json(folder / splits_file, splits, strict=True, indent=2)
    return {
        "version": version,
        "splits": splits,
        "scene_conditions": dict(zip(names, conditions, strict=True)),
        "num_samples": num_scenes * samples_per_scene,
        "num_images": writer.num_images,
        "annotations": writer.annotations,
    }
