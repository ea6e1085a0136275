"""Random but plausible driving scenes: an ego car on a straight road and objects around it.

Everything here is plain data and 2D (yaw-only) kinematics; the nuScenes tables, images and
captions are derived from it in the sibling modules. The ego-frame boxes computed here are the
ground truth the readers are tested against, so they are computed directly (rotate by the ego
yaw, subtract its position), independently of the quaternion chain the reader uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mta_plugin.boxes import DETECTION_CLASSES

SAMPLE_INTERVAL_US = 500_000
"""nuScenes key frames are 2 Hz: 0.5 s between samples."""

OBJECT_RANGE = 45.0
"""Objects start within this many metres of the ego car, along and across the road."""

VEHICLES = ("car", "truck", "construction_vehicle", "bus", "trailer")
CYCLES = ("motorcycle", "bicycle")


@dataclass(frozen=True)
class ObjectKind:
    """What kind of object to place and how it behaves.

    Attributes:
        category: nuScenes category name, e.g. ``"vehicle.car"``.
        detection: Detection class, or ``None`` for categories the detector ignores.
        size: Mean ``(w, l, h)`` in metres.
        moving_prob: Probability that an instance moves.
        speed: ``(low, high)`` speed in m/s when moving.
        noun: Word used in captions.
    """

    category: str
    detection: str | None
    size: tuple[float, float, float]
    moving_prob: float
    speed: tuple[float, float]
    noun: str


KINDS: dict[str, ObjectKind] = {
    k.category: k
    for k in (
        ObjectKind("vehicle.car", "car", (1.95, 4.6, 1.73), 0.55, (3.0, 13.0), "car"),
        ObjectKind("vehicle.truck", "truck", (2.5, 6.9, 2.8), 0.45, (3.0, 10.0), "truck"),
        ObjectKind(
            "vehicle.construction",
            "construction_vehicle",
            (2.8, 6.4, 3.2),
            0.25,
            (1.0, 4.0),
            "construction vehicle",
        ),
        ObjectKind("vehicle.bus.rigid", "bus", (2.95, 11.2, 3.5), 0.5, (3.0, 10.0), "bus"),
        ObjectKind("vehicle.bus.bendy", "bus", (2.95, 16.0, 3.4), 0.5, (3.0, 9.0), "bendy bus"),
        ObjectKind("vehicle.trailer", "trailer", (2.9, 12.3, 3.9), 0.3, (3.0, 9.0), "trailer"),
        ObjectKind(
            "movable_object.barrier", "barrier", (2.5, 0.5, 1.0), 0.0, (0.0, 0.0), "barrier"
        ),
        ObjectKind(
            "vehicle.motorcycle", "motorcycle", (0.77, 2.1, 1.47), 0.6, (3.0, 12.0), "motorcycle"
        ),
        ObjectKind("vehicle.bicycle", "bicycle", (0.6, 1.7, 1.28), 0.6, (2.0, 6.0), "bicycle"),
        ObjectKind(
            "human.pedestrian.adult",
            "pedestrian",
            (0.67, 0.73, 1.77),
            0.6,
            (0.8, 1.8),
            "pedestrian",
        ),
        ObjectKind(
            "human.pedestrian.child", "pedestrian", (0.5, 0.5, 1.2), 0.6, (0.8, 1.5), "child"
        ),
        ObjectKind(
            "human.pedestrian.construction_worker",
            "pedestrian",
            (0.7, 0.75, 1.8),
            0.4,
            (0.5, 1.5),
            "construction worker",
        ),
        ObjectKind(
            "movable_object.trafficcone",
            "traffic_cone",
            (0.41, 0.41, 1.07),
            0.0,
            (0.0, 0.0),
            "traffic cone",
        ),
        # Categories outside the 10 detection classes: written to the tables and rendered,
        # then dropped (and counted) by the reader, as in the real data.
        ObjectKind(
            "movable_object.pushable_pullable", None, (0.6, 0.7, 1.1), 0.0, (0.0, 0.0), "trolley"
        ),
        ObjectKind("movable_object.debris", None, (0.6, 0.6, 0.3), 0.0, (0.0, 0.0), "debris"),
        ObjectKind("animal", None, (0.4, 0.8, 0.6), 0.5, (0.5, 2.0), "animal"),
        ObjectKind(
            "vehicle.emergency.police", None, (2.0, 5.0, 1.8), 0.5, (3.0, 12.0), "police car"
        ),
    )
}
"""Object kinds keyed by nuScenes category name."""

CLASS_FREQUENCIES: dict[str, float] = {
    "car": 0.40,
    "pedestrian": 0.18,
    "barrier": 0.12,
    "traffic_cone": 0.08,
    "truck": 0.07,
    "trailer": 0.025,
    "bus": 0.02,
    "construction_vehicle": 0.02,
    "motorcycle": 0.02,
    "bicycle": 0.02,
    "ignored": 0.045,
}
"""Default share of each detection class (nuScenes-like imbalance) and of ignored categories."""

_CATEGORY_WEIGHTS: dict[str, dict[str, float]] = {
    "bus": {"vehicle.bus.rigid": 0.9, "vehicle.bus.bendy": 0.1},
    "pedestrian": {
        "human.pedestrian.adult": 0.85,
        "human.pedestrian.child": 0.05,
        "human.pedestrian.construction_worker": 0.10,
    },
    "ignored": {
        "movable_object.pushable_pullable": 0.4,
        "movable_object.debris": 0.3,
        "animal": 0.1,
        "vehicle.emergency.police": 0.2,
    },
}

ALL_CATEGORIES: tuple[str, ...] = (
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.wheelchair",
    "human.pedestrian.stroller",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.construction_worker",
    "animal",
    "vehicle.car",
    "vehicle.motorcycle",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.truck",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.trailer",
    "movable_object.barrier",
    "movable_object.trafficcone",
    "movable_object.pushable_pullable",
    "movable_object.debris",
    "static_object.bicycle_rack",
)
"""The 23 nuScenes v1.0 categories, all written to ``category.json``."""


@dataclass(frozen=True)
class SceneObject:
    """One object instance, moving at constant velocity in the global frame.

    Attributes:
        kind: What it is.
        size: ``(w, l, h)`` in metres.
        position: Global ``(x, y)`` of the box centre at the scene's first sample.
        z: Global height of the box centre (boxes stand on the ground, z = 0).
        yaw: Global heading, radians.
        velocity: Global ``(vx, vy)`` in m/s (zero when parked).
        attribute: nuScenes attribute name, or ``None`` (barriers, cones, ignored kinds).
        brightness: Render brightness factor of this instance, for variety.
        paint: Paint colour name of the painted variant (:mod:`~mta_plugin.data.synthetic.paint`), else ``None``.
    """

    kind: ObjectKind
    size: tuple[float, float, float]
    position: tuple[float, float]
    z: float
    yaw: float
    velocity: tuple[float, float]
    attribute: str | None
    brightness: float
    paint: str | None = None

    @property
    def moving(self) -> bool:
        """Whether the object moves."""
        return math.hypot(*self.velocity) > 0.0


@dataclass(frozen=True)
class Scene:
    """A scene: ego trajectory, objects and per-annotation sensor statistics.

    ``num_lidar_pts``, ``num_radar_pts`` and ``visibility`` are ``[num_objects, num_samples]``.
    """

    index: int
    name: str
    description: str
    weather: str
    time_of_day: str
    location: str
    start_time_us: int
    ego_start: tuple[float, float]
    ego_yaw: float
    ego_speed: float
    ego_yaw_rate: float
    num_samples: int
    objects: tuple[SceneObject, ...]
    num_lidar_pts: np.ndarray
    num_radar_pts: np.ndarray
    visibility: np.ndarray

    def time_of(self, sample: int) -> float:
        """Seconds since the first sample."""
        return sample * SAMPLE_INTERVAL_US * 1e-6

    def timestamp_of(self, sample: int) -> int:
        """Unix time stamp of a sample in microseconds."""
        return self.start_time_us + sample * SAMPLE_INTERVAL_US

    def ego_pose(self, sample: int) -> tuple[float, float, float]:
        """Global ``(x, y, yaw)`` of the ego car at a sample (constant speed and yaw rate)."""
        t = self.time_of(sample)
        x0, y0 = self.ego_start
        yaw = self.ego_yaw + self.ego_yaw_rate * t
        if abs(self.ego_yaw_rate) < 1e-9:
            dx, dy = (
                self.ego_speed * t * math.cos(self.ego_yaw),
                self.ego_speed * t * math.sin(self.ego_yaw),
            )
        else:
            r = self.ego_speed / self.ego_yaw_rate
            dx = r * (math.sin(yaw) - math.sin(self.ego_yaw))
            dy = -r * (math.cos(yaw) - math.cos(self.ego_yaw))
        return x0 + dx, y0 + dy, yaw

    def object_pose(self, obj: SceneObject, sample: int) -> tuple[float, float]:
        """Global ``(x, y)`` of an object's centre at a sample."""
        t = self.time_of(sample)
        return obj.position[0] + obj.velocity[0] * t, obj.position[1] + obj.velocity[1] * t

    def ego_boxes(self, sample: int) -> np.ndarray:
        """Decoded ego-frame boxes ``[num_objects, 9]`` of all objects at a sample."""
        ex, ey, eyaw = self.ego_pose(sample)
        c, s = math.cos(eyaw), math.sin(eyaw)
        out = np.zeros((len(self.objects), 9), dtype=np.float64)
        for i, obj in enumerate(self.objects):
            gx, gy = self.object_pose(obj, sample)
            dx, dy = gx - ex, gy - ey
            vx, vy = obj.velocity
            out[i] = (
                c * dx + s * dy,
                -s * dx + c * dy,
                obj.z,
                *obj.size,
                (obj.yaw - eyaw + math.pi) % (2 * math.pi) - math.pi,
                c * vx + s * vy,
                -s * vx + c * vy,
            )
        return out


def _pick(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    p = np.array([weights[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _pick_kind(
    rng: np.random.Generator, class_frequencies: dict[str, float], kinds: dict[str, ObjectKind]
) -> ObjectKind:
    group = _pick(rng, class_frequencies)
    if group in _CATEGORY_WEIGHTS:
        return kinds[_pick(rng, _CATEGORY_WEIGHTS[group])]
    return next(k for k in kinds.values() if k.detection == group)


def _attribute(
    rng: np.random.Generator, kind: ObjectKind, moving: bool, in_lane: bool
) -> str | None:
    """An attribute consistent with the class and the motion."""
    cls = kind.detection
    if cls in VEHICLES or kind.category == "vehicle.emergency.police":
        return "vehicle.moving" if moving else ("vehicle.stopped" if in_lane else "vehicle.parked")
    if cls in CYCLES:
        if moving:
            return "cycle.with_rider"
        return "cycle.with_rider" if rng.random() < 0.2 else "cycle.without_rider"
    if cls == "pedestrian":
        if moving:
            return "pedestrian.moving"
        return "pedestrian.standing" if rng.random() < 0.8 else "pedestrian.sitting_lying_down"
    return None


def _layout(
    rng: np.random.Generator, kind: ObjectKind, moving: bool, ego_travel: float
) -> tuple[float, float, float, bool]:
    """Ego-frame ``(x, y, yaw)`` at the first sample and whether the object is in a lane.

    Right-hand traffic: the ego car drives along +x in the lane y = 0; y = -3.5 is the other
    lane in its direction, y = 3.5 and 7.0 are oncoming lanes, kerbs at |y| ~ 8.5.
    """
    cls = kind.detection
    x = float(rng.uniform(-OBJECT_RANGE, OBJECT_RANGE))
    jitter = float(rng.normal(0.0, 0.25))
    if cls in VEHICLES or cls in CYCLES or kind.category == "vehicle.emergency.police":
        if moving:
            lane = float(rng.choice([-3.5, 3.5, 7.0]))
            return x, lane + jitter, (0.0 if lane < 0 else math.pi) + rng.normal(0, 0.03), True
        if rng.random() < 0.3:  # stopped in a lane next to the ego car's
            lane = float(rng.choice([-3.5, 3.5]))
            return x, lane + jitter, (0.0 if lane < 0 else math.pi) + rng.normal(0, 0.03), True
        side = float(rng.choice([-1.0, 1.0]))
        heading = float(rng.choice([0.0, math.pi]))
        return x, side * (10.0 + abs(jitter)), heading + rng.normal(0, 0.08), False
    if cls == "pedestrian" and moving and rng.random() < 0.3:  # crossing, clear of the ego path
        x = float(rng.uniform(ego_travel + 10.0, ego_travel + 25.0))
        return x, float(rng.uniform(-8.0, 8.0)), float(rng.choice([-1, 1])) * math.pi / 2, True
    if cls == "pedestrian" or kind.detection is None:
        side = float(rng.choice([-1.0, 1.0]))
        heading = (
            float(rng.choice([0.0, math.pi])) + rng.normal(0, 0.3)
            if moving
            else float(rng.uniform(-math.pi, math.pi))
        )
        return x, side * float(rng.uniform(10.5, 14.0)), heading, False
    if cls == "barrier":  # lining the kerb, long side (w) along the road
        side = float(rng.choice([-1.0, 1.0]))
        return x, side * float(rng.uniform(8.0, 9.0)), math.pi / 2 + rng.normal(0, 0.05), False
    side = float(rng.choice([-1.0, 1.0]))  # traffic cone
    return x, side * float(rng.uniform(6.0, 8.5)), float(rng.uniform(-math.pi, math.pi)), False


def _fits(placed: list[tuple[float, float, float]], x: float, y: float, radius: float) -> bool:
    """No overlap (bounding circles, 0.3 m margin) with placed objects or the ego car."""
    if math.hypot(x - 1.5, y) < radius + 3.0:
        return False
    return all(math.hypot(x - px, y - py) >= radius + pr + 0.3 for px, py, pr in placed)


def sample_scene(
    rng: np.random.Generator,
    index: int,
    num_samples: int,
    num_objects: int,
    weather: str,
    time_of_day: str,
    class_frequencies: dict[str, float] | None = None,
    kinds: dict[str, ObjectKind] | None = None,
) -> Scene:
    """Draw one scene.

    Args:
        rng: Random generator (the only source of randomness).
        index: Scene index (name ``scene-<index+1:04d>``).
        num_samples: Key frames in the scene, 0.5 s apart.
        num_objects: Objects to try to place (fewer if they do not fit).
        weather: ``"rainy"`` or ``"sunny"``.
        time_of_day: ``"night"`` or ``"day"``.
        class_frequencies: Share of each detection class (and ``"ignored"``); defaults to
            :data:`CLASS_FREQUENCIES`.
        kinds: The object kinds by category; defaults to :data:`KINDS` (the painted variant passes
            :func:`~mta_plugin.data.synthetic.paint.painted_kinds`).
    """
    freqs = class_frequencies or CLASS_FREQUENCIES
    kinds = KINDS if kinds is None else kinds
    ego_speed = 0.0 if rng.random() < 0.2 else float(rng.uniform(2.0, 10.0))
    ego_yaw_rate = float(rng.uniform(-0.08, 0.08)) if rng.random() < 0.3 else 0.0
    ego_yaw = float(rng.uniform(-math.pi, math.pi))
    ego_start = (float(rng.uniform(300.0, 1500.0)), float(rng.uniform(300.0, 1500.0)))
    ego_travel = ego_speed * (num_samples - 1) * SAMPLE_INTERVAL_US * 1e-6
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    objects: list[SceneObject] = []
    placed: list[tuple[float, float, float]] = []
    for _ in range(num_objects):
        kind = _pick_kind(rng, freqs, kinds)
        size = tuple(float(v * rng.uniform(0.9, 1.1)) for v in kind.size)
        moving = bool(rng.random() < kind.moving_prob)
        radius = 0.5 * math.hypot(size[0], size[1])
        for _attempt in range(30):
            x, y, yaw, in_lane = _layout(rng, kind, moving, ego_travel)
            if _fits(placed, x, y, radius):
                break
        else:
            continue
        placed.append((x, y, radius))
        speed = float(rng.uniform(*kind.speed)) if moving else 0.0
        gyaw = (ego_yaw + yaw + math.pi) % (2 * math.pi) - math.pi
        objects.append(
            SceneObject(
                kind=kind,
                size=size,  # type: ignore[arg-type]
                position=(ego_start[0] + c * x - s * y, ego_start[1] + s * x + c * y),
                z=size[2] / 2.0,
                yaw=gyaw,
                velocity=(speed * math.cos(gyaw), speed * math.sin(gyaw)),
                attribute=_attribute(rng, kind, moving, in_lane),
                brightness=float(rng.uniform(0.85, 1.0)),
            )
        )
    scene = Scene(
        index=index,
        name=f"scene-{index + 1:04d}",
        description="",
        weather=weather,
        time_of_day=time_of_day,
        location=str(rng.choice(LOCATIONS)),
        start_time_us=_start_time(rng, index, time_of_day),
        ego_start=ego_start,
        ego_yaw=ego_yaw,
        ego_speed=ego_speed,
        ego_yaw_rate=ego_yaw_rate,
        num_samples=num_samples,
        objects=tuple(objects),
        num_lidar_pts=np.zeros((len(objects), num_samples), dtype=np.int64),
        num_radar_pts=np.zeros((len(objects), num_samples), dtype=np.int64),
        visibility=np.zeros((len(objects), num_samples), dtype=np.int64),
    )
    _sensor_statistics(rng, scene)
    return _with_description(scene)


LOCATIONS: tuple[str, ...] = (
    "singapore-onenorth",
    "singapore-hollandvillage",
    "singapore-queenstown",
    "boston-seaport",
)


def _start_time(rng: np.random.Generator, index: int, time_of_day: str) -> int:
    """Microsecond time stamp: one scene per day from 2018-07-01 UTC, at day or night hours."""
    day = 1_530_403_200 + 86_400 * index  # 2018-07-01T00:00:00Z
    hour = rng.uniform(11.0, 14.0) if time_of_day == "night" else rng.uniform(1.0, 9.0)
    return int((day + hour * 3600.0) * 1_000_000)


def _sensor_statistics(rng: np.random.Generator, scene: Scene) -> None:
    """Fill lidar/radar point counts and visibility levels (1..4) per annotation, in place.

    Lidar points fall off with the squared distance and grow with the visible surface; 5% of
    annotations are fully occluded (0 points), as are small objects far away, like in nuScenes.
    """
    for k in range(scene.num_samples):
        boxes = scene.ego_boxes(k)
        for i, obj in enumerate(scene.objects):
            dist = max(math.hypot(boxes[i, 0], boxes[i, 1]), 2.0)
            w, l, h = obj.size
            seen = 0.0 if rng.random() < 0.05 else float(rng.uniform(0.3, 1.2))
            scene.num_lidar_pts[i, k] = int(2500.0 * 0.5 * (w + l) * h / dist**2 * seen)
            is_vehicle = obj.kind.detection in VEHICLES
            scene.num_radar_pts[i, k] = int(rng.integers(0, 6)) if is_vehicle and dist < 70 else 0
            scene.visibility[i, k] = 1 + int(np.searchsorted([0.4, 0.6, 0.8], min(seen, 1.0)))


def _with_description(scene: Scene) -> Scene:
    """Scene description in nuScenes style, e.g. ``"Night, rain, ego driving, cars, peds"``."""
    parts = []
    if scene.time_of_day == "night":
        parts.append("night")
    if scene.weather == "rainy":
        parts.append("rain")
    if scene.ego_speed == 0.0:
        parts.append("ego waiting")
    elif scene.ego_yaw_rate > 0:
        parts.append("ego turning left")
    elif scene.ego_yaw_rate < 0:
        parts.append("ego turning right")
    else:
        parts.append("ego driving straight")
    counts: dict[str, int] = {}
    for obj in scene.objects:
        if obj.kind.detection is not None:
            counts[obj.kind.detection] = counts.get(obj.kind.detection, 0) + 1
    common = sorted(counts, key=lambda name: (-counts[name], DETECTION_CLASSES.index(name)))
    parts.extend(_PLURALS[name] for name in common[:3])
    text = ", ".join(parts)
    return Scene(**{**scene.__dict__, "description": text[0].upper() + text[1:]})


_PLURALS = {
    "car": "cars",
    "truck": "trucks",
    "construction_vehicle": "construction vehicles",
    "bus": "buses",
    "trailer": "trailers",
    "barrier": "barriers",
    "motorcycle": "motorcycles",
    "bicycle": "bicycles",
    "pedestrian": "pedestrians",
    "traffic_cone": "traffic cones",
}
