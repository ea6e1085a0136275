"""``CaptionCoherence``: does a caption say what its box shows (class, direction, distance)? DDP-safe.

The paper motivates DCA by "a lack of coherence between the predicted bounding boxes and the generated
captions": a box labelled ``pedestrian`` captioned "a moving car". m@IoU=k and the GT-box metrics compare
captions with *GT captions*; this metric compares each caption with *its own prediction*, no ground
truth needed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torchmetrics import Metric

from mta_plugin.errors import DataFormatError
from mta_plugin.metrics.functional.coherence import (
    FACTS,
    check_coherence_options,
    coherence_counts,
    coherence_values,
)


class CaptionCoherence(Metric):
    """Fraction of captioned predictions whose caption agrees with the box's class, direction and distance.

    For each captioned prediction (``boxes[k]``, ``labels[k]``, ``captions[k]`` of a sample; the
    ``det_*`` boxes are not captioned and not read), a word-level parser
    (:func:`~mta_plugin.metrics.functional.coherence.parse_caption`) reads up to three facts from the
    caption; each fact found is *checked* against the prediction:

    * ``coherence/class``: the caption's subject names the predicted class;
    * ``coherence/direction``: the stated direction around the ego car holds for the box centre;
    * ``coherence/distance``: the stated distance holds for the box centre's ground-plane range;

    each the fraction of checked captions that agree (NaN when no caption was checkable, like the other
    metrics' empty values: left out of the logger, ``null`` in ``results.json``), with
    ``coherence/<fact>_count`` the number of checked captions and ``coherence/captions`` all captions.
    The states are seven ``sum``-reduced counters, so ranks merge exactly.

    **Class.** Captions are split into lower-case words (hyphens and apostrophes split words) and
    matched, longest phrase first, against the synonyms of the 10 nuScenes classes
    (:data:`~mta_plugin.metrics.functional.coherence.CLASS_SYNONYMS`, plurals included), whole words
    only ("scar" is no car):

    * car: car, sedan, SUV, van, minivan, hatchback, coupe, station wagon, jeep, taxi, convertible,
      automobile, limousine;
    * truck: truck, lorry, pickup; bus: bus, minibus, trolleybus; trailer: trailer, semitrailer, caravan;
    * construction_vehicle: construction vehicle / machine / machinery, excavator, bulldozer, crane,
      backhoe, digger, road roller, steamroller, front / wheel loader, skid steer;
    * pedestrian: pedestrian, person, people, man, woman, child, kid, boy, girl, adult, toddler, guy,
      lady, gentleman, human, jogger, passerby, (construction) worker, police officer, policeman / -woman;
    * motorcycle: motorcycle, motorbike, motor bike / cycle, scooter, moped, motorcyclist, dirt bike;
    * bicycle: bicycle, bike, cyclist, bicyclist, push bike;
    * traffic_cone: traffic / safety / road cone, cone; barrier: (road / jersey / concrete) barrier, barricade.

    The assignments follow the nuScenes annotator instructions (vans and SUVs are cars, pick-ups trucks,
    scooters motorcycles). Phrases naming no object are skipped: "the ego car", "bus stop", "bike lane",
    "pedestrian crossing"... A caption naming any class is checkable; it agrees when its **subject**, the
    *first* class named, is the predicted class: "a car next to a truck" agrees with ``car`` only (TOD3Cap
    captions mention neighbours). One exception: a person riding a cycle ("a man riding a bicycle", "a
    woman on a scooter") is the cycle, as nuScenes annotates riders as part of their cycle.

    **Direction.** The first direction stated relative to the ego car: "in front of" / "ahead of" /
    "behind" the ego car; "in|on|at|to the <d> [side | hand side | corner] [of the ego car]" with <d> one
    of front, back / rear, left, right or a diagonal (front left, left front, back right, rear left...);
    bare "ahead", "in front", "behind"; "to the ego car's left". Each maps to the centre of one of 8
    sectors of 45° (``direction_phrase``'s: front 0°, front left 45°, left 90°, ..., x forward, y left).
    The box agrees when its bearing ``atan2(y, x)`` lies within the sector widened by ``angle_tolerance``
    on each side: the default 22.5° accepts ±45° around the stated centre, the stated sector and the
    near half of each neighbour, so a "front left" at 44° or 46° never flips, and a plain "left" holds
    for the 90° quadrant a 4-way reading gives it. Not read as the object's direction: phrases relative
    to anything else ("to the left of the truck", "on the right side of the road", "behind it"), a side
    naming a place ("in the left lane") and "to the <d>" after a motion verb ("driving to the left").

    **Distance.** The first number in digits followed by m / meter(s) / metre(s) ("about 12 meters
    away", "12 m", "12.5 metres", "15 meters behind the ego car"); it agrees when ``|stated − hypot(x,
    y)| <= max(distance_abs_tol, distance_rel_tol · hypot(x, y))`` (default 2 m or 20 %). Not read:
    sizes ("12 meters long", "2 m in width"), speeds ("10 m/s"), bounds ("within 10 m", "more than 5
    meters"), distances from anything else ("3 meters from the curb") and numbers in words.

    **Cannot parse** (not checkable, never counted wrong): negations ("no car"), generic nouns
    ("vehicle", "object", "rider"), clock or compass directions ("at 2 o'clock", "north"), left / right
    without an article ("turning left"), directions relative to other objects, and distances other than
    to the ego car. The bearing is taken from the ego frame's origin, the ego car's rear axle in nuScenes.

    Args:
        angle_tolerance: degrees beyond the stated 45° sector's edges still taken as agreeing, in
            [0, 157.5].
        distance_abs_tol: metres, the absolute part of the distance tolerance.
        distance_rel_tol: the relative part of the distance tolerance (of the box range).
        kwargs: passed to :class:`torchmetrics.Metric`.

    Raises:
        MTAConfigError: for a tolerance out of range.

    Example:
        >>> box = lambda x, y: [x, y, 0.0, 2.0, 4.5, 1.6, 0.0, 0.0, 0.0]
        >>> metric = CaptionCoherence()
        >>> metric.update([{"boxes": torch.tensor([box(10.0, 8.0), box(0.0, -6.0)]), "labels": torch.tensor([0, 8]),
        ...                 "captions": ["A moving car about 13 meters away in the front left of the ego car.",
        ...                              "A moving car to the right of the ego car."]}],
        ...               [{}])
        >>> {k: float(v) for k, v in metric.compute().items()}  # doctest: +NORMALIZE_WHITESPACE
        {'coherence/class': 0.5, 'coherence/direction': 1.0, 'coherence/distance': 1.0,
         'coherence/class_count': 2.0, 'coherence/direction_count': 2.0, 'coherence/distance_count': 1.0,
         'coherence/captions': 2.0}
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, angle_tolerance: float = 22.5, distance_abs_tol: float = 2.0, distance_rel_tol: float = 0.2,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        check_coherence_options(angle_tolerance, distance_abs_tol, distance_rel_tol)
        self.angle_tolerance = float(angle_tolerance)
        self.distance_abs_tol = float(distance_abs_tol)
        self.distance_rel_tol = float(distance_rel_tol)
        for name in self._count_names():
            self.add_state(name, default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")

    @staticmethod
    def _count_names() -> list[str]:
        return [f"{fact}_{kind}" for fact in FACTS for kind in ("checked", "agree")] + ["captions"]

    def update(self, preds: Sequence[Mapping], targets: Sequence[Mapping] | None = None) -> None:
        """Check one batch's captions against their predictions.

        Args:
            preds: per sample ``{"boxes": [K, 9] decoded ego-frame boxes, "labels": [K] int indices into
                :data:`~mta_plugin.boxes.DETECTION_CLASSES`, "captions": list[str] (K), ...}``.
            targets: accepted for the metrics' common signature (``metric.update(preds, targets)``) and
                not used beyond checking there is one per sample.

        Raises:
            DataFormatError: naming the sample and field at fault (a caption count or label count that
                is not the box count, a label outside the classes, boxes not [K, 9]).
        """
        if targets is not None and len(targets) != len(preds):
            raise DataFormatError(f"Expected as many `preds` as `targets`, got {len(preds)} and {len(targets)}")
        counts = coherence_counts(preds, self.angle_tolerance, self.distance_abs_tol, self.distance_rel_tol)
        for name, value in counts.items():
            setattr(self, name, getattr(self, name) + value)

    def compute(self) -> dict[str, torch.Tensor]:
        """``coherence/class``, ``/direction``, ``/distance``, their ``_count`` and ``coherence/captions``.

        Returns:
            0-d float64 tensors on the metric's device, equal to
            :func:`~mta_plugin.metrics.functional.caption_coherence` on the same predictions.
        """
        return coherence_values({name: getattr(self, name) for name in self._count_names()}, self.device)
