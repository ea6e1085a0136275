"""Rendering puts each box where the pinhole model projects it, nearest box on top."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.data import NuScenesCaptionDataModule
from mta_plugin.data.cameras import CAMERA_RIG
from mta_plugin.data.geometry import box_corners
from mta_plugin.data.synthetic import CLASS_COLOURS, render_camera
from mta_plugin.data.synthetic.render import render_background

SIZE = (64, 36)
FRONT = CAMERA_RIG[0]


def _project(point_ego: np.ndarray, camera=FRONT, size=SIZE) -> np.ndarray:
    k = camera.intrinsic(size)
    p = (point_ego - np.asarray(camera.translation)) @ camera.ego_from_camera_rotation()
    return (k @ p)[:2] / p[2]


def _box(x: float, y: float, w: float, l: float, h: float, yaw: float) -> np.ndarray:
    return np.array([[x, y, h / 2, w, l, h, yaw, 0.0, 0.0]])


def test_object_in_front_colours_its_projected_centre() -> None:
    box = _box(12.0, 1.5, 2.0, 4.5, 1.8, math.pi)  # heading towards the ego car
    image = render_camera(box, [CLASS_COLOURS["car"]], FRONT, SIZE)
    u, v = _project(box[0, :3])
    pixel = image[int(v), int(u)]
    assert tuple(pixel) == CLASS_COLOURS["car"]  # the front face, unshaded, by day
    background = render_background(SIZE, FRONT.intrinsic(SIZE)[1, 2], "sunny", "day")
    # Pixels outside the projected corners keep the background.
    uv = np.array([_project(c) for c in box_corners(box)[0]])
    outside = (int(uv[:, 0].max()) + 3, int(v))
    assert tuple(image[outside[1], outside[0]]) == tuple(background[outside[1], outside[0]])
    # Pixels inside the projected box all changed.
    u0, u1 = math.ceil(uv[:, 0].min()), math.floor(uv[:, 0].max())
    v0, v1 = math.ceil(uv[:, 1].min()), math.floor(uv[:, 1].max())
    assert np.all(
        np.any(
            image[v0 + 1 : v1 - 1, u0 + 1 : u1 - 1] != background[v0 + 1 : v1 - 1, u0 + 1 : u1 - 1],
            axis=-1,
        )
    )


def test_painter_order_nearer_box_wins() -> None:
    near = _box(8.0, 0.0, 1.0, 1.0, 1.5, math.pi)  # front face towards the camera
    far = _box(20.0, 0.0, 3.0, 3.0, 3.0, 0.0)
    colours = [CLASS_COLOURS["pedestrian"], CLASS_COLOURS["truck"]]
    for order in ([0, 1], [1, 0]):
        boxes = np.concatenate([near, far])[order]
        image = render_camera(boxes, [colours[i] for i in order], FRONT, SIZE)
        u, v = _project(near[0, :3])
        assert tuple(image[int(v), int(u)]) == CLASS_COLOURS["pedestrian"]


def test_boxes_behind_the_camera_or_through_the_near_plane() -> None:
    background = render_background(SIZE, FRONT.intrinsic(SIZE)[1, 2], "sunny", "day")
    behind = render_camera(_box(-10.0, 0.0, 2.0, 4.0, 1.5, 0.0), [(255, 0, 0)], FRONT, SIZE)
    assert np.array_equal(behind, background)
    # A long trailer next to the ego car crosses the near plane of CAM_FRONT: clipped, drawn.
    crossing = render_camera(
        _box(0.0, -4.0, 2.9, 14.0, 3.9, 0.0), [CLASS_COLOURS["trailer"]], FRONT, SIZE
    )
    assert (crossing != background).any()


def test_night_and_rain_change_the_light() -> None:
    box = _box(12.0, 0.0, 2.0, 4.5, 1.8, math.pi)
    day = render_camera(box, [CLASS_COLOURS["car"]], FRONT, SIZE)
    night = render_camera(box, [CLASS_COLOURS["car"]], FRONT, SIZE, time_of_day="night")
    rain = render_camera(
        box, [CLASS_COLOURS["car"]], FRONT, SIZE, weather="rainy", rng=np.random.default_rng(0)
    )
    assert night.mean() < 0.5 * day.mean()
    assert not np.array_equal(rain, day)


def _nearest_class(pixel: np.ndarray) -> str:
    direction = pixel / max(np.linalg.norm(pixel), 1e-6)
    names = list(DETECTION_CLASSES)
    scores = [
        np.dot(direction, np.array(CLASS_COLOURS[n]) / np.linalg.norm(CLASS_COLOURS[n]))
        for n in names
    ]
    return names[int(np.argmax(scores))]


@pytest.mark.filterwarnings("ignore::mta_plugin.errors.MTAWarning")
def test_batch_pixels_at_projected_centres_have_the_class_colour(tiny_dataset) -> None:
    """End to end: resized JPEGs + batch intrinsics/cam2ego locate the objects."""
    dm = NuScenesCaptionDataModule(
        tiny_dataset.root, image_size=(128, 72), batch_size=12, shuffle=False
    )
    checked = 0
    for batch in dm.train_dataloader():
        for b in range(len(batch["sample_tokens"])):
            boxes, labels = batch["gt_boxes"][b].double(), batch["gt_labels"][b]
            if not len(boxes) or batch["scene_meta"][b]["time_of_day"] == "night":
                continue
            ego2cam = torch.linalg.inv(batch["cam2ego"][b, 0].double())
            k = batch["intrinsics"][b, 0].double()
            centres = boxes[:, :3] @ ego2cam[:3, :3].T + ego2cam[:3, 3]
            uv = (centres @ k.T)[:, :2] / centres[:, 2:3]
            corners = (
                torch.from_numpy(box_corners(boxes.numpy())) @ ego2cam[:3, :3].T + ego2cam[:3, 3]
            )
            for i in range(len(boxes)):
                if centres[i, 2] < 2.0 or corners[i, :, 2].min() < 0.5:
                    continue
                cuv = (corners[i] @ k.T)[:, :2] / corners[i, :, 2:3]
                span = cuv.max(0).values - cuv.min(0).values
                u, v = uv[i].tolist()
                if span.min() < 8 or not (0 <= u < 128 and 0 <= v < 72):
                    continue
                # Only objects that nothing nearer covers at that pixel.
                covered = False
                for j in range(len(boxes)):
                    if j != i and centres[j, 2] < centres[i, 2] and corners[j, :, 2].min() > 0.1:
                        juv = (corners[j] @ k.T)[:, :2] / corners[j, :, 2:3]
                        lo, hi = juv.min(0).values, juv.max(0).values
                        covered |= bool(lo[0] <= u <= hi[0] and lo[1] <= v <= hi[1])
                if covered:
                    continue
                pixel = batch["images"][b, 0, :, int(v), int(u)].numpy() * 255
                assert _nearest_class(pixel) == DETECTION_CLASSES[int(labels[i])], (
                    pixel,
                    labels[i],
                )
                checked += 1
    assert checked >= 2
