"""Render synthetic camera images: flat-shaded 3D boxes over a sky/ground background.

Each box is drawn as its camera-facing faces (at most three), clipped at the near plane and
projected with the pinhole model; boxes are painted far to near (painter's algorithm), so
nearer objects occlude farther ones. Colours are class-specific and faces are shaded by their
side (front brightest, back darkest), so a small CNN can learn class, position, size and
heading from the pixels. Night scales all light down; rain greys the sky and adds streaks.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from mta_plugin.data.cameras import CameraSpec
from mta_plugin.data.geometry import box_corners

CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "car": (220, 30, 30),
    "truck": (30, 80, 230),
    "construction_vehicle": (245, 205, 0),
    "bus": (255, 120, 0),
    "trailer": (140, 40, 210),
    "barrier": (250, 250, 250),
    "motorcycle": (0, 215, 215),
    "bicycle": (20, 200, 40),
    "pedestrian": (255, 60, 190),
    "traffic_cone": (150, 75, 10),
    "ignored": (120, 110, 60),
}
"""RGB colour per detection class; ``"ignored"`` for categories outside the 10 classes."""

# Faces as corner indices of geometry.box_corners, with their shade factor.
FACES: tuple[tuple[tuple[int, int, int, int], float], ...] = (
    ((0, 1, 5, 4), 1.0),  # front (heading side)
    ((2, 3, 7, 6), 0.55),  # back
    ((3, 0, 4, 7), 0.75),  # left
    ((1, 2, 6, 5), 0.75),  # right
    ((4, 5, 6, 7), 0.9),  # top
    ((0, 3, 2, 1), 0.4),  # bottom
)

SIDE_FACES = 4
"""The first four :data:`FACES` are the sides: corners ``(b0, b1, t1, t0)``, ``t0`` above ``b0``, ``t1`` above
``b1``."""

NEAR_PLANE = 0.1
"""Metres; face polygons are clipped to camera depth >= this before projection."""

_SKY = {  # (top colour, horizon colour)
    ("sunny", "day"): ((105, 155, 225), (190, 210, 235)),
    ("rainy", "day"): ((135, 140, 150), (170, 172, 178)),
    ("sunny", "night"): ((8, 10, 25), (30, 32, 50)),
    ("rainy", "night"): ((15, 16, 22), (38, 40, 46)),
}
_GROUND = {  # (horizon colour, bottom colour)
    ("sunny", "day"): ((125, 125, 120), (85, 85, 85)),
    ("rainy", "day"): ((95, 97, 103), (62, 64, 70)),
    ("sunny", "night"): ((40, 40, 44), (22, 22, 24)),
    ("rainy", "night"): ((36, 37, 42), (20, 21, 24)),
}
LIGHT = {"day": 1.0, "night": 0.45}
"""Brightness factor of objects by time of day."""
RAIN_GREY = np.array([125.0, 130.0, 140.0])
RAIN_BLEND = 0.2


def _gradient(a: tuple[int, ...], b: tuple[int, ...], n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1.0 - t) * np.asarray(a, dtype=np.float64) + t * np.asarray(b, dtype=np.float64)


def render_background(
    image_size: tuple[int, int],
    horizon: float,
    weather: str,
    time_of_day: str,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Sky above the horizon row, ground below, rain streaks when rainy: ``uint8 [H, W, 3]``."""
    width, height = image_size
    split = int(np.clip(round(horizon), 0, height))
    key = (weather, time_of_day)
    rows = np.concatenate(
        [_gradient(*_SKY[key], split), _gradient(*_GROUND[key], height - split)], axis=0
    )
    image = np.repeat(rows[:, None, :], width, axis=1)
    if weather == "rainy" and rng is not None:
        count = max(1, width * height // 120)
        xs = rng.integers(0, width, count)
        ys = rng.integers(0, height, count)
        lengths = rng.integers(2, max(3, height // 12), count)
        streak = np.array([200.0, 200.0, 210.0]) * LIGHT[time_of_day]
        for x, y, n in zip(xs, ys, lengths, strict=True):
            image[y : y + n, x] = 0.6 * image[y : y + n, x] + 0.4 * streak
    return np.clip(image, 0, 255).astype(np.uint8)


def _clip_near(points: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon ``[k, 3]`` to ``z >= NEAR_PLANE``."""
    out = []
    for i in range(len(points)):
        a, b = points[i], points[(i + 1) % len(points)]
        a_in, b_in = a[2] >= NEAR_PLANE, b[2] >= NEAR_PLANE
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR_PLANE - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out).reshape(-1, 3)


def face_colour(
    colour: tuple[int, int, int], shade: float, brightness: float, weather: str, time_of_day: str
) -> tuple[int, int, int]:
    """Final RGB of a face: class colour x face shade x instance brightness x light, rain tint."""
    rgb = np.asarray(colour, dtype=np.float64) * shade * brightness
    if weather == "rainy":
        rgb = (1.0 - RAIN_BLEND) * rgb + RAIN_BLEND * RAIN_GREY * shade
    rgb = np.clip(rgb * LIGHT[time_of_day], 0, 255)
    return (int(rgb[0]), int(rgb[1]), int(rgb[2]))


def render_camera(
    boxes: np.ndarray,
    colours: list[tuple[int, int, int]],
    camera: CameraSpec,
    image_size: tuple[int, int],
    weather: str = "sunny",
    time_of_day: str = "day",
    brightness: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
    trims: list[tuple[int, int, int] | None] | None = None,
    trim_height: float = 0.35,
) -> np.ndarray:
    """Render one camera image of ego-frame boxes.

    Args:
        boxes: Decoded ego-frame boxes ``[n, >=7]`` ``(x, y, z, w, l, h, yaw, ...)``.
        colours: RGB colour of each box (e.g. from :data:`CLASS_COLOURS`).
        camera: The camera (its calibration defines the projection).
        image_size: ``(width, height)``.
        weather: ``"sunny"`` or ``"rainy"``.
        time_of_day: ``"day"`` or ``"night"``.
        brightness: Per-box brightness factors, default 1.
        rng: Randomness for rain streaks (none drawn without it).
        trims: Per box, the colour of a band along the bottom ``trim_height`` of its side faces, or
            ``None`` for none (the painted variant's look-alike classes).
        trim_height: Share of the side faces' height the trim covers.

    Returns:
        ``uint8 [H, W, 3]`` RGB image.

    Example:
        >>> from mta_plugin.data.cameras import CAMERA_RIG
        >>> box = np.array([[10.0, 0.0, 0.9, 2.0, 4.5, 1.8, 3.14159]])
        >>> img = render_camera(box, [CLASS_COLOURS["car"]], CAMERA_RIG[0], (64, 36))
        >>> tuple(img[20, 33])  # the car's front face at the image centre
        (np.uint8(220), np.uint8(30), np.uint8(30))
    """
    k = camera.intrinsic(image_size)
    rot = camera.ego_from_camera_rotation()
    cam_pos = np.asarray(camera.translation, dtype=np.float64)
    canvas = Image.fromarray(
        render_background(image_size, k[1, 2], weather, time_of_day, rng), mode="RGB"
    )
    draw = ImageDraw.Draw(canvas)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, np.shape(boxes)[-1])
    if len(boxes):
        corners = box_corners(boxes)  # [n, 8, 3] in ego
        distance = np.linalg.norm(boxes[:, :3] - cam_pos, axis=1)
        gain = np.ones(len(boxes)) if brightness is None else np.asarray(brightness)
        for i in np.argsort(-distance, kind="stable"):  # far to near
            centre = boxes[i, :3]
            trim = trims[i] if trims is not None else None
            for f, (face, shade) in enumerate(FACES):
                pts = corners[i, list(face)]
                face_centre = pts.mean(axis=0)
                if np.dot(face_centre - centre, cam_pos - face_centre) <= 0:  # back face
                    continue
                light = (shade, float(gain[i]), weather, time_of_day)
                if trim is not None and f < SIDE_FACES:
                    band, body = _split_side(pts, trim_height)
                    _fill(draw, band, face_colour(trim, *light), cam_pos, rot, k)
                    _fill(draw, body, face_colour(colours[i], *light), cam_pos, rot, k)
                else:
                    _fill(draw, pts, face_colour(colours[i], *light), cam_pos, rot, k)
    return np.asarray(canvas)


def _split_side(pts: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
    """A side face ``(b0, b1, t1, t0)`` cut at ``height`` of its height: the bottom band and the rest above it."""
    b0, b1, t1, t0 = pts
    m0, m1 = b0 + height * (t0 - b0), b1 + height * (t1 - b1)
    return np.stack([b0, b1, m1, m0]), np.stack([m0, m1, t1, t0])


def _fill(
    draw: ImageDraw.ImageDraw,
    pts: np.ndarray,
    colour: tuple[int, int, int],
    cam_pos: np.ndarray,
    rot: np.ndarray,
    k: np.ndarray,
) -> None:
    """Project an ego-frame polygon into the camera (clipped at the near plane) and fill it."""
    polygon = _clip_near((pts - cam_pos) @ rot)
    if len(polygon) < 3:
        return
    uv = polygon @ k.T
    uv = np.clip(uv[:, :2] / uv[:, 2:3], -1e5, 1e5)
    draw.polygon([(float(u), float(v)) for u, v in uv], fill=colour)
