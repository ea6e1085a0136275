"""The painted variant of the synthetic data: a fact that only the cameras show, for a positive control of MTA.

In the default data every caption is a template of what the box code already holds (class by size, distance,
direction, motion), so an alignment loss on the caption can teach the captioner nothing the LM loss and the box
token do not. With ``paint=True`` (:func:`~mta_plugin.data.synthetic.generate_synthetic_dataset`):

* every object gets a **paint colour**, one of :data:`PAINTS`, drawn uniformly from a random stream of its own, so
  it is independent of the class, the place and the motion; the colour covers the
  object's faces (the class colour is gone: the class is told by shape and size alone) and the captions name it
  (``"A red parked car about 12 meters away ..."``). The box code cannot carry it; only the image features can.
* the **look-alike classes** :data:`LOOKALIKE_CLASSES` (truck and construction vehicle) share one size and one
  motion model (:func:`painted_kinds`) and are told apart only by the **trim**, a band of paint along the bottom
  of their sides (:data:`TRIMS`): a detector and a captioner can disagree on which one an object is, which is
  what Detection-Captioning Alignment acts on.

Example:
    >>> caption_colour("A red parked car about 12 meters away behind the ego car, not moving.")
    'red'
    >>> strip_colour("A red parked car about 12 meters away.")
    'A parked car about 12 meters away.'
    >>> caption_colour("A parked car.") is None
    True
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence

import numpy as np

from mta_plugin.data.synthetic.scenes import KINDS, ObjectKind

PAINTS: dict[str, tuple[int, int, int]] = {
    "red": (205, 35, 35),
    "blue": (35, 80, 215),
    "green": (40, 165, 60),
    "yellow": (230, 200, 30),
}
"""Paint colour name (the word the captions use) → RGB. Chance of a uniform guess: 1 / len(PAINTS)."""

PAINT_NAMES: tuple[str, ...] = tuple(PAINTS)

LOOKALIKE_CLASSES: tuple[str, str] = ("truck", "construction_vehicle")
"""Detection classes that share one size and motion in the painted variant; only the trim tells them apart."""

LOOKALIKE_SIZE: tuple[float, float, float] = (2.7, 6.6, 3.0)
"""Mean ``(w, l, h)`` of both look-alike classes (between the default truck and construction vehicle)."""

LOOKALIKE_MOTION: tuple[float, tuple[float, float]] = (0.4, (2.0, 8.0))
"""``(moving_prob, speed range)`` of both look-alike classes."""

TRIMS: dict[str, tuple[int, int, int]] = {"truck": (245, 245, 245), "construction_vehicle": (20, 20, 20)}
"""Colour of the band along the bottom of the sides of each look-alike class (white trucks, black diggers)."""

TRIM_HEIGHT = 0.35
"""Share of a side face's height the trim covers."""

PAINT_STREAM = 5
"""The generator's stream of the paint draws, ``default_rng([seed, PAINT_STREAM, scene index])``."""

_PAINT_WORD = re.compile(r"\b(" + "|".join(PAINT_NAMES) + r")\b", re.IGNORECASE)


def painted_kinds() -> dict[str, ObjectKind]:
    """The object kinds of the painted variant: :data:`~mta_plugin.data.synthetic.scenes.KINDS` with the look-alike
    classes given one size and one motion model."""
    moving_prob, speed = LOOKALIKE_MOTION
    out = dict(KINDS)
    for category, kind in KINDS.items():
        if kind.detection in LOOKALIKE_CLASSES:
            out[category] = dataclasses.replace(kind, size=LOOKALIKE_SIZE, moving_prob=moving_prob, speed=speed)
    return out


def draw_paints(seed: int, scene_index: int, count: int) -> list[str]:
    """The paint colour of each of a scene's ``count`` objects, uniform over :data:`PAINTS`, from its own stream."""
    rng = np.random.default_rng([seed, PAINT_STREAM, scene_index])
    return [PAINT_NAMES[int(i)] for i in rng.integers(0, len(PAINT_NAMES), size=count)]


def trim_colour(detection: str | None) -> tuple[int, int, int] | None:
    """The trim of a look-alike class, ``None`` for every other class."""
    return TRIMS.get(detection or "")


def caption_colour(text: str, names: Sequence[str] = PAINT_NAMES) -> str | None:
    """The first paint colour a caption names (case-insensitive, whole words), ``None`` if it names none."""
    for match in _PAINT_WORD.finditer(text):
        word = match.group(1).lower()
        if word in names:
            return word
    return None


def strip_colour(text: str) -> str:
    """The caption without its paint words (and the spaces they leave), e.g. BLA's target without the fact."""
    return re.sub(r"\s{2,}", " ", _PAINT_WORD.sub("", text)).replace(" ,", ",").replace(" .", ".").strip()


def colour_index(captions: Sequence[str], names: Mapping[str, int] | None = None) -> list[int]:
    """``1 + PAINT_NAMES.index(colour)`` of each caption's colour, ``0`` for a caption that names none."""
    lookup = names if names is not None else {name: i + 1 for i, name in enumerate(PAINT_NAMES)}
    return [lookup.get(caption_colour(c) or "", 0) for c in captions]
