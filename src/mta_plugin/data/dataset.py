"""Torch dataset of nuScenes samples with TOD3Cap captions, and the batch collate function.

One item is one key-frame sample: its six camera images (resized, intrinsics rescaled to
match), the camera extrinsics, and its objects with boxes, labels, attributes, point counts
and captions. Objects are filtered once, when the dataset is built:

1. centre outside the BEV point-cloud range (x and y only, like mmdet3d's
   ``ObjectRangeFilter``) -> dropped, counted as ``out_of_range``;
2. ``num_lidar_pts + num_radar_pts == 0`` (BEVFormer's ``use_valid_flag``) -> dropped,
   counted as ``no_points``;
3. beyond ``max_objects`` per sample -> the farthest from the ego car are dropped, counted as
   ``over_max_objects``.

The batch contract (see :func:`collate_caption_batch`) is what the rest of the package codes
against; do not change its keys.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.data.captions import CaptionStats, CaptionTable, warn_fallbacks
from mta_plugin.data.nuscenes_reader import SampleRecord
from mta_plugin.errors import DataFormatError, MTAConfigError

log = logging.getLogger(__name__)

DEFAULT_POINT_CLOUD_RANGE: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
"""BEVFormer's ``point_cloud_range`` (x_min, y_min, z_min, x_max, y_max, z_max), metres."""

BATCH_KEYS: tuple[str, ...] = (
    "images",
    "intrinsics",
    "cam2ego",
    "gt_boxes",
    "gt_labels",
    "gt_attributes",
    "gt_num_pts",
    "gt_captions",
    "ann_tokens",
    "sample_tokens",
    "scene_meta",
)
"""Keys of a collated batch."""


@dataclass
class FilterStats:
    """How many objects the dataset kept and why it dropped the others."""

    total: int = 0
    kept: int = 0
    out_of_range: int = 0
    no_points: int = 0
    over_max_objects: int = 0

    def summary(self) -> str:
        """One line for logs."""
        return (
            f"kept {self.kept} of {self.total} objects (dropped {self.out_of_range} outside the "
            f"point-cloud range, {self.no_points} with no lidar/radar points, "
            f"{self.over_max_objects} over max_objects)"
        )


def check_image_size(image_size: Any) -> tuple[int, int]:
    """``(width, height)`` as two positive ints, or :class:`MTAConfigError`."""
    if (
        not isinstance(image_size, Sequence)
        or isinstance(image_size, str)
        or len(image_size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in image_size)
    ):
        raise MTAConfigError(
            "Expected `image_size` to be (width, height), two positive integers, "
            f"got {image_size!r}"
        )
    return int(image_size[0]), int(image_size[1])


def check_point_cloud_range(pc_range: Any) -> tuple[float, ...]:
    """Six numbers with min < max per axis, or :class:`MTAConfigError`."""
    values = tuple(pc_range) if isinstance(pc_range, Sequence) else ()
    if (
        len(values) != 6
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        or not all(values[i] < values[i + 3] for i in range(3))
    ):
        raise MTAConfigError(
            "Expected `point_cloud_range` to be (x_min, y_min, z_min, x_max, y_max, z_max) with "
            f"min < max, got {pc_range!r}"
        )
    return tuple(float(v) for v in values)


def check_max_objects(max_objects: Any) -> int | None:
    """``None`` or a positive int, or :class:`MTAConfigError`."""
    if max_objects is not None and (
        not isinstance(max_objects, int) or isinstance(max_objects, bool) or max_objects < 1
    ):
        raise MTAConfigError(
            f"Expected `max_objects` to be a positive integer or None, got {max_objects!r}"
        )
    return max_objects


@dataclass(frozen=True)
class _Item:
    """The filtered, ready-to-load description of one sample."""

    record: SampleRecord
    keep: np.ndarray
    captions: list[str]
    intrinsics: np.ndarray
    cam2ego: np.ndarray


class NuScenesCaptionDataset(Dataset):
    """Samples with six resized camera images and captioned ego-frame objects.

    Args:
        samples: Records from :class:`~mta_plugin.data.nuscenes_reader.NuScenesReader`.
        captions: The caption table.
        image_size: ``(width, height)`` the images are resized to.
        point_cloud_range: BEV range filter (only x and y are used).
        max_objects: Keep at most this many objects per sample (the nearest), ``None`` for all.
        name: Split name, used in messages.

    Warns:
        MTAWarning: Once, if some kept objects got the fallback caption.
    """

    def __init__(
        self,
        samples: Sequence[SampleRecord],
        captions: CaptionTable,
        image_size: Sequence[int] = (160, 90),
        point_cloud_range: Sequence[float] = DEFAULT_POINT_CLOUD_RANGE,
        max_objects: int | None = None,
        name: str = "",
    ) -> None:
        self.image_size = check_image_size(image_size)
        self.point_cloud_range = check_point_cloud_range(point_cloud_range)
        self.max_objects = check_max_objects(max_objects)
        self.name = name
        self.filter_stats = FilterStats()
        self.caption_stats = CaptionStats()
        self._items = [self._prepare(record, captions) for record in samples]
        where = f" of split {name!r}" if name else ""
        if captions.path is not None:
            where += f" (`{captions.path}`)"
        warn_fallbacks(self.caption_stats, captions.fallback, where)
        log.info("dataset %s: %d samples, %s", name, len(self._items), self.filter_stats.summary())

    def _keep_mask(self, record: SampleRecord) -> np.ndarray:
        x_min, y_min, _, x_max, y_max, _ = self.point_cloud_range
        boxes = record.boxes
        in_range = (
            (boxes[:, 0] >= x_min)
            & (boxes[:, 0] <= x_max)
            & (boxes[:, 1] >= y_min)
            & (boxes[:, 1] <= y_max)
        )
        has_points = (record.num_lidar_pts + record.num_radar_pts) > 0
        keep = in_range & has_points
        stats = self.filter_stats
        stats.total += len(boxes)
        stats.out_of_range += int((~in_range).sum())
        stats.no_points += int((in_range & ~has_points).sum())
        if self.max_objects is not None and keep.sum() > self.max_objects:
            distance = np.where(keep, np.hypot(boxes[:, 0], boxes[:, 1]), np.inf)
            nearest = np.argsort(distance, kind="stable")[: self.max_objects]
            capped = np.zeros_like(keep)
            capped[nearest] = True
            stats.over_max_objects += int(keep.sum() - capped.sum())
            keep = capped
        stats.kept += int(keep.sum())
        return keep

    def _prepare(self, record: SampleRecord, captions: CaptionTable) -> _Item:
        keep = self._keep_mask(record)
        tokens = [t for t, k in zip(record.ann_tokens, keep, strict=True) if k]
        texts, _ = captions.final_captions(tokens, self.caption_stats)
        width, height = self.image_size
        intrinsics = np.stack([cam.intrinsic for cam in record.cameras])
        scale = np.array([[width / cam.width, height / cam.height, 1.0] for cam in record.cameras])
        intrinsics = intrinsics * scale[:, :, None]  # row i of K scaled by the axis factor
        cam2ego = np.stack([cam.cam2ego for cam in record.cameras])
        return _Item(record, keep, texts, intrinsics.astype(np.float32), cam2ego.astype(np.float32))

    def __len__(self) -> int:
        return len(self._items)

    @property
    def samples(self) -> list[SampleRecord]:
        """The sample records, in dataset order."""
        return [item.record for item in self._items]

    def ann_tokens_of(self, index: int) -> list[str]:
        """Annotation tokens of the kept objects of one sample (no image loading)."""
        item = self._items[index]
        return [t for t, k in zip(item.record.ann_tokens, item.keep, strict=True) if k]

    def captions_of(self, index: int) -> list[str]:
        """Captions of the kept objects of one sample (no image loading)."""
        return list(self._items[index].captions)

    def all_captions(self) -> list[str]:
        """Every distinct caption of the kept objects, in first-seen order (fallback included)."""
        return list(dict.fromkeys(c for item in self._items for c in item.captions))

    def class_counts(self) -> dict[str, int]:
        """Kept objects per detection class (all 10 classes, zeros included)."""
        counts = np.zeros(len(DETECTION_CLASSES), dtype=np.int64)
        for item in self._items:
            counts += np.bincount(item.record.labels[item.keep], minlength=len(DETECTION_CLASSES))
        return {name: int(n) for name, n in zip(DETECTION_CLASSES, counts, strict=True)}

    def _load_image(self, path: Any, expected: tuple[int, int]) -> torch.Tensor:
        try:
            with Image.open(path) as image:
                if image.size != expected:
                    raise DataFormatError(
                        f"Expected image `{path}` to be {expected[0]}x{expected[1]} as its "
                        f"sample_data record says, got {image.size[0]}x{image.size[1]}"
                    )
                if image.format == "JPEG":
                    # Decode at a reduced DCT scale that still covers the target size: loading
                    # a 1600x900 JPEG at 200x112 took 6 ms instead of 15 ms on our CPU.
                    image.draft("RGB", self.image_size)
                image = image.convert("RGB")
                if image.size != self.image_size:
                    image = image.resize(self.image_size, Image.Resampling.BILINEAR)
                pixels = np.asarray(image, dtype=np.uint8)
        except (FileNotFoundError, OSError) as err:
            raise DataFormatError(f"Expected a readable image at `{path}`, got {err}") from err
        return torch.from_numpy(pixels.copy()).permute(2, 0, 1)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self._items[index]
        record, keep = item.record, item.keep
        images = torch.stack(
            [self._load_image(cam.path, (cam.width, cam.height)) for cam in record.cameras]
        )
        return {
            "images": images.float().div_(255.0),
            "intrinsics": torch.from_numpy(item.intrinsics),
            "cam2ego": torch.from_numpy(item.cam2ego),
            "gt_boxes": torch.from_numpy(record.boxes[keep].astype(np.float32)),
            "gt_labels": torch.from_numpy(record.labels[keep].astype(np.int64)),
            "gt_attributes": torch.from_numpy(record.attributes[keep].astype(np.int64)),
            "gt_num_pts": torch.from_numpy(
                (record.num_lidar_pts + record.num_radar_pts)[keep].astype(np.int64)
            ),
            "gt_captions": list(item.captions),
            "ann_tokens": self.ann_tokens_of(index),
            "sample_token": record.token,
            "scene_meta": {
                "scene_token": record.scene_token,
                "scene_name": record.scene_name,
                "description": record.description,
                "weather": record.weather,
                "time_of_day": record.time_of_day,
            },
        }


def _check_finite_gt(item: dict[str, Any]) -> None:
    """A NaN/inf GT box would poison every loss of the batch: refuse it here, naming the sample."""
    boxes = item["gt_boxes"]
    finite = torch.isfinite(boxes).all(dim=1) if boxes.ndim == 2 else torch.isfinite(boxes).all().reshape(1)
    if not bool(finite.all()):
        rows = torch.nonzero(~finite).flatten().tolist()
        tokens = list(item.get("ann_tokens") or [])
        first = f", annotation {tokens[rows[0]]!r}" if rows[0] < len(tokens) else ""
        raise DataFormatError(
            f"Expected finite `gt_boxes` for sample {item.get('sample_token', '<unknown>')!r}, got NaN or "
            f"inf in object row(s) {rows[:5]}{first}"
        )


def collate_caption_batch(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Collate dataset items into the batch contract.

    ========================  =============================================================
    ``images``                float32 ``[B, 6, 3, H, W]`` in [0, 1]
    ``intrinsics``            float32 ``[B, 6, 3, 3]`` for the resized images
    ``cam2ego``               float32 ``[B, 6, 4, 4]`` camera -> ego frame of the sample
    ``gt_boxes``              list[B] of float32 ``[n_i, 9]`` (x, y, z, w, l, h, yaw, vx, vy)
    ``gt_labels``             list[B] of int64 ``[n_i]`` into ``DETECTION_CLASSES``
    ``gt_attributes``         list[B] of int64 ``[n_i]`` into ``ATTRIBUTES``, -1 when none
    ``gt_num_pts``            list[B] of int64 ``[n_i]`` lidar + radar points
    ``gt_captions``           list[B] of list[str] (``final_caption`` per object)
    ``ann_tokens``            list[B] of list[str]
    ``sample_tokens``         list[str]
    ``scene_meta``            list[B] of dict(scene_token, scene_name, description, weather,
                              time_of_day)
    ========================  =============================================================
    """
    if not items:
        raise MTAConfigError("Expected `items` to hold at least one dataset item, got none")
    for item in items:
        _check_finite_gt(item)
    return {
        "images": torch.stack([it["images"] for it in items]),
        "intrinsics": torch.stack([it["intrinsics"] for it in items]),
        "cam2ego": torch.stack([it["cam2ego"] for it in items]),
        "gt_boxes": [it["gt_boxes"] for it in items],
        "gt_labels": [it["gt_labels"] for it in items],
        "gt_attributes": [it["gt_attributes"] for it in items],
        "gt_num_pts": [it["gt_num_pts"] for it in items],
        "gt_captions": [it["gt_captions"] for it in items],
        "ann_tokens": [it["ann_tokens"] for it in items],
        "sample_tokens": [it["sample_token"] for it in items],
        "scene_meta": [it["scene_meta"] for it in items],
    }
