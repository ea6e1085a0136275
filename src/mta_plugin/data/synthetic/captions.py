"""TOD3Cap-style captions of a synthetic object, from its class, attribute, place and motion.

Example final caption: ``"A moving car about 12 meters away in the front left of the ego car,
driving away."``; the five sub-captions describe the same facts one at a time. An object of the
painted variant (:mod:`~mta_plugin.data.synthetic.paint`) is named with its paint colour first:
``"A red moving car about 12 meters away ..."``.
"""

from __future__ import annotations

import math

import numpy as np

from mta_plugin.data.synthetic.scenes import CYCLES, SceneObject

_STATE_WORDS = {
    "vehicle.moving": "moving",
    "vehicle.parked": "parked",
    "vehicle.stopped": "stopped",
    "cycle.with_rider": "ridden",
    "cycle.without_rider": "parked",
    "pedestrian.moving": "walking",
    "pedestrian.standing": "standing",
    "pedestrian.sitting_lying_down": "sitting",
}

_DIRECTIONS = (
    "in front of the ego car",
    "in the front left of the ego car",
    "to the left of the ego car",
    "in the back left of the ego car",
    "behind the ego car",
    "in the back right of the ego car",
    "to the right of the ego car",
    "in the front right of the ego car",
)


def direction_phrase(x: float, y: float) -> str:
    """One of 8 sectors of 45 degrees around the ego car (x forward, y left).

    Example:
        >>> direction_phrase(10.0, 8.0), direction_phrase(-10.0, 0.5)
        ('in the front left of the ego car', 'behind the ego car')
    """
    angle = math.degrees(math.atan2(y, x)) % 360.0
    return _DIRECTIONS[int(((angle + 22.5) % 360.0) // 45.0)]


def _verb(obj: SceneObject) -> str:
    if obj.kind.detection == "pedestrian" or obj.kind.category == "animal":
        return "walking"
    if obj.kind.detection in CYCLES:
        return "riding"
    return "driving"


def motion_phrase(obj: SceneObject, box: np.ndarray) -> str:
    """How the object moves relative to the ego car, from its ego-frame position and velocity."""
    x, y, vx, vy = box[0], box[1], box[7], box[8]
    speed = math.hypot(vx, vy)
    if speed < 0.3:
        return "not moving"
    radial = (vx * x + vy * y) / max(math.hypot(x, y), 1e-6)
    verb = _verb(obj)
    if radial > 0.5 * speed:
        return f"{verb} away"
    if radial < -0.5 * speed:
        return f"{verb} towards the ego car"
    return f"{verb} to the left" if vy > 0 else f"{verb} to the right"


def _article(word: str) -> str:
    return "An" if word[0] in "aeiou" else "A"


def object_captions(obj: SceneObject, box: np.ndarray) -> dict[str, str]:
    """The TOD3Cap record (``final_caption`` and five sub-captions) of one annotation.

    Args:
        obj: The object.
        box: Its decoded ego-frame box ``[9]`` at this sample.
    """
    state = _STATE_WORDS.get(obj.attribute or "", "")
    noun = f"{state} {obj.kind.noun}" if state else obj.kind.noun
    if obj.attribute == "cycle.with_rider":
        noun = f"{obj.kind.noun} with a rider"
    if obj.paint:
        noun = f"{obj.paint} {noun}"
    article = _article(noun)
    distance = max(1, round(math.hypot(box[0], box[1])))
    where = direction_phrase(box[0], box[1])
    motion = motion_phrase(obj, box)
    if obj.kind.detection == "pedestrian":
        place = "on the road" if abs(box[1]) < 8.0 else "on the sidewalk"
    else:
        place = "on the road" if abs(box[1]) < 8.0 else "on the side of the road"
    return {
        "final_caption": f"{article} {noun} about {distance} meters away {where}, {motion}.",
        "attribute_caption": f"{article} {noun}.",
        "depth_caption": f"It is about {distance} meters away from the ego car.",
        "localization_caption": f"It is {where}.",
        "motion_caption": f"It is {motion}.",
        "map_caption": f"It is {place}.",
    }
