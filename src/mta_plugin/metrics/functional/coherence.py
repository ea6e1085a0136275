"""Coherence between a prediction's box / class and its caption: the functional twin of ``CaptionCoherence``.

MTA's DCA is motivated by "a lack of coherence between the predicted bounding boxes and the generated
captions" (e.g. a box labelled ``pedestrian`` captioned "a moving car"). This module reads three facts
out of a caption with a small word-level parser and checks each against the captioned prediction:

* **class** — the object class the caption names (nuScenes synonyms, e.g. "sedan" → ``car``), against
  the predicted label;
* **direction** — where the caption puts the object around the ego car ("in the front left of the ego
  car", "to the left", "behind"), against the bearing of the box centre ``atan2(y, x)`` (x forward,
  y left: :func:`mta_plugin.data.synthetic.captions.direction_phrase`'s convention);
* **distance** — a stated distance ("about 12 meters away", "12 m", "12.5 metres"), against the box
  centre's ground-plane range ``hypot(x, y)``.

A caption is *checkable* for a fact when the parser finds that fact in it; the score of a fact is the
fraction of checkable captions that agree with the prediction (NaN when none is checkable). The rules
(what is parsed, the tolerances, captions naming several objects) are documented on
:class:`~mta_plugin.metrics.CaptionCoherence`.

Example:
    >>> import torch
    >>> preds = [{"boxes": torch.tensor([[10.0, 8, 0, 2, 4.5, 1.6, 0, 0, 0], [0.0, -6, 0, .7, .7, 1.8, 0, 0, 0]]),
    ...           "labels": torch.tensor([0, 8]),
    ...           "captions": ["A moving car about 13 meters away in the front left of the ego car.",
    ...                        "A moving car to the right of the ego car."]}]
    >>> {k: float(v) for k, v in caption_coherence(preds).items()}  # doctest: +NORMALIZE_WHITESPACE
    {'coherence/class': 0.5, 'coherence/direction': 1.0, 'coherence/distance': 1.0, 'coherence/class_count': 2.0,
     'coherence/direction_count': 2.0, 'coherence/distance_count': 1.0, 'coherence/captions': 2.0}
    >>> parse_caption("A pedestrian walking on the sidewalk to the front left of the ego car")
    CaptionFacts(label='pedestrian', bearing=45.0, distance=None)
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import torch

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.errors import DataFormatError, MTAConfigError

COHERENCE_METRICS = ("coherence/class", "coherence/direction", "coherence/distance", "coherence/class_count",
                     "coherence/direction_count", "coherence/distance_count", "coherence/captions")
"""Every key :func:`caption_coherence` and :class:`~mta_plugin.metrics.CaptionCoherence` return."""

FACTS = ("class", "direction", "distance")

# --------------------------------------------------------------------------------------- vocabulary
# Words naming each nuScenes detection class, following the nuScenes annotator instructions where they
# decide (vans, SUVs and jeeps are cars; pick-ups and lorries are trucks; scooters and mopeds are
# motorcycles; cranes and excavators are construction vehicles; construction workers and police officers
# are pedestrians). Plurals are added by `_plurals`. Generic words ("vehicle", "object", "rider", "biker")
# name no class.
CLASS_SYNONYMS: dict[str, tuple[str, ...]] = {
    "car": ("car", "sedan", "suv", "van", "minivan", "hatchback", "coupe", "station wagon", "jeep", "taxi",
            "convertible", "automobile", "limousine"),
    "truck": ("truck", "lorry", "pickup", "semi truck"),
    "construction_vehicle": ("construction vehicle", "construction machine", "construction machinery",
                             "excavator", "bulldozer", "crane", "backhoe", "digger", "road roller",
                             "steamroller", "front loader", "wheel loader", "skid steer"),
    "bus": ("bus", "minibus", "trolleybus"),
    "trailer": ("trailer", "semitrailer", "caravan"),
    "barrier": ("barrier", "road barrier", "jersey barrier", "concrete barrier", "barricade"),
    "motorcycle": ("motorcycle", "motorbike", "motor bike", "motor cycle", "scooter", "moped", "motorcyclist",
                   "dirt bike"),
    "bicycle": ("bicycle", "bike", "cyclist", "bicyclist", "push bike"),
    "pedestrian": ("pedestrian", "person", "people", "man", "woman", "child", "kid", "boy", "girl", "adult",
                   "toddler", "guy", "lady", "gentleman", "human", "jogger", "passerby", "construction worker",
                   "worker", "police officer", "policeman", "policewoman"),
    "traffic_cone": ("traffic cone", "cone", "safety cone", "road cone"),
}
"""Phrases (lower case, words separated by one space) naming each class; plurals are matched too."""

NON_OBJECT_PHRASES: tuple[str, ...] = (
    "ego car", "ego vehicle", "bus stop", "bus station", "bus lane", "bike lane", "bicycle lane", "cycle lane",
    "bike path", "bicycle path", "bike rack", "bicycle rack", "car park", "pedestrian crossing",
    "pedestrian crosswalk", "pedestrian walkway", "pedestrian path", "pedestrian bridge", "pedestrian zone",
    "pedestrian area", "pedestrian island",
)
"""Phrases that contain a class word but name no object of that class (matched before the class words)."""

_IRREGULAR = {"man": "men", "woman": "women", "child": "children", "person": "persons", "gentleman": "gentlemen",
              "policeman": "policemen", "policewoman": "policewomen", "passerby": "passersby", "people": "peoples"}


def _plurals(word: str) -> tuple[str, ...]:
    if word in _IRREGULAR:
        return word, _IRREGULAR[word]
    if word.endswith(("s", "x", "ch", "sh")):
        return word, word + "es", word + "ses"  # bus: buses, busses
    if word.endswith("y") and word[-2] not in "aeiou":
        return word, word[:-1] + "ies"
    return word, word + "s"


def _phrase_table() -> dict[tuple[str, ...], str | None]:
    table: dict[tuple[str, ...], str | None] = {}
    for label, phrases in CLASS_SYNONYMS.items():
        assert label in DETECTION_CLASSES, label
        for phrase in phrases:
            *head, last = phrase.split()
            for form in _plurals(last):
                table[(*head, form)] = label
    for phrase in NON_OBJECT_PHRASES:
        *head, last = phrase.split()
        for form in _plurals(last):
            table[(*head, form)] = None
    return table


_PHRASES = _phrase_table()
_LONGEST = max(map(len, _PHRASES))
_CLASS_STARTS = frozenset(p[0] for p, label in _PHRASES.items() if label is not None)

# --------------------------------------------------------------------------------------- tokens
_TOKEN = re.compile(r"[a-z]+|\d+(?:\.\d+)?|[.,;:!?()/]")
_PUNCT = frozenset(".,;:!?()/")
_DETERMINERS = frozenset({"the", "a", "an", "this", "that", "another", "some"})
_EGO = frozenset({"ego", "us", "me", "our"})
_PRONOUNS = frozenset({"it", "them", "him", "her", "which", "its", "his", "their"})

# direction words: bearing in degrees (x forward = 0, y left = +90)
_FRONT_BACK = {"front": 0.0, "back": 180.0, "rear": 180.0}
_SIDES = {"left": 90.0, "right": -90.0}
_PREPOSITIONS = frozenset({"in", "on", "at", "to"})
_DIRECTION_STARTS = _PREPOSITIONS | {"ahead", "behind"}
_OPTIONAL_AFTER = frozenset({"hand", "side", "sides", "corner"})
# "in the left lane", "on the right sidewalk": a place named by its side, not the object's bearing
_PLACE_NOUNS = frozenset({"lane", "lanes", "turn", "sidewalk", "pavement", "shoulder", "curb", "kerb", "edge",
                          "road", "street", "parking", "door", "mirror", "wheel", "signal", "indicator", "light",
                          "lights", "seat", "bumper", "blinker"})
# "driving to the left", "walks to the right": a motion, not a position
_MOTION_VERBS = frozenset({
    "driving", "drives", "drive", "walking", "walks", "walk", "riding", "rides", "ride", "moving", "moves", "move",
    "turning", "turns", "turn", "heading", "heads", "head", "going", "goes", "go", "crossing", "crosses", "cross",
    "travelling", "traveling", "travels", "running", "runs", "run", "cycling", "merging", "merges", "veering",
    "veers", "swerving", "steering", "pulling", "pulls", "backing", "reversing", "changing", "coming", "comes",
    "passing", "passes", "looking", "looks", "facing", "faces", "pointing", "points", "parking", "pedaling",
})

# distance
_METRE_UNITS = frozenset({"m", "meter", "meters", "metre", "metres", "mtr", "mtrs"})
_SIZE_WORDS = frozenset({"long", "wide", "tall", "high", "deep", "thick", "apart", "across", "per", "/", "longer",
                         "wider", "taller", "higher", "shorter", "narrower", "lower"})
_DIMENSIONS = frozenset({"length", "width", "height", "size", "diameter", "long", "wide", "tall", "high"})
_BOUND_WORDS = frozenset({"within", "under", "over", "beyond", "than", "least", "most"})


def tokenize(caption: str) -> list[str]:
    """Lower-case words, numbers (``12``, ``12.5``) and punctuation; hyphens and apostrophes split words.

    Example:
        >>> tokenize("A white SUV, 12.5m away (front-left).")
        ['a', 'white', 'suv', ',', '12.5', 'm', 'away', '(', 'front', 'left', ')', '.']
    """
    return _TOKEN.findall(caption.lower())


@dataclass(frozen=True)
class CaptionFacts:
    """What :func:`parse_caption` read from a caption (``None``: the caption does not say).

    Attributes:
        label: the subject's detection class (a name of :data:`~mta_plugin.boxes.DETECTION_CLASSES`).
        bearing: the stated direction's centre in degrees about the ego car (0 = front, 90 = left,
            180 = back, -90 = right; diagonals at ±45 and ±135).
        distance: the stated distance in metres.
    """

    label: str | None
    bearing: float | None
    distance: float | None


@lru_cache(maxsize=1 << 16)
def parse_caption(caption: str) -> CaptionFacts:
    """The class, direction and distance a caption states about its subject (the first of each).

    Results are cached by caption text (generated captions repeat).

    Example:
        >>> parse_caption("A white sedan parked on the right side of the road, about 15 meters behind the ego car.")
        CaptionFacts(label='car', bearing=180.0, distance=15.0)
        >>> parse_caption("It is to the left of the bus stop.")
        CaptionFacts(label=None, bearing=None, distance=None)
    """
    tokens = tokenize(caption)
    return CaptionFacts(caption_class(tokens), caption_bearing(tokens), caption_distance(tokens))


# --------------------------------------------------------------------------------------- class
def class_mentions(tokens: Sequence[str]) -> list[tuple[int, int, str]]:
    """``(start, end, class)`` of every class phrase, longest phrase first, left to right."""
    out: list[tuple[int, int, str]] = []
    i = 0
    while i < len(tokens):
        for size in range(min(_LONGEST, len(tokens) - i), 0, -1):
            phrase = tuple(tokens[i:i + size])
            if phrase in _PHRASES:
                label = _PHRASES[phrase]
                if label is not None:
                    out.append((i, i + size, label))
                i += size
                break
        else:
            i += 1
    return out


def caption_class(tokens: Sequence[str]) -> str | None:
    """The class of the caption's subject: its first class phrase, or ``None`` when it names none.

    One exception: a person riding a cycle ("a man riding a bicycle", "a woman on a scooter") is that
    cycle, as nuScenes annotates a rider as part of the cycle (``cycle.with_rider``).
    """
    mentions = class_mentions(tokens)
    if not mentions:
        return None
    _, end, label = mentions[0]
    if label == "pedestrian" and len(mentions) > 1:
        start, _, second = mentions[1]
        between = tokens[end:start]
        if (second in ("bicycle", "motorcycle") and len(between) <= 4 and not _PUNCT.intersection(between)
                and {"riding", "rides", "ride", "on", "astride"}.intersection(between)):
            return second
    return label


# --------------------------------------------------------------------------------------- direction
def _reference(tokens: Sequence[str], j: int) -> str:
    """What a spatial phrase ending before ``tokens[j]`` is relative to: ``"ego"``, ``"other"`` or ``"none"``."""
    k, determiner = j, False
    while k < len(tokens) and tokens[k] in _DETERMINERS:
        k, determiner = k + 1, True
    if k < len(tokens) and tokens[k] in _EGO:
        return "ego"
    if determiner or (k < len(tokens) and (tokens[k] in _PRONOUNS or tokens[k] in _CLASS_STARTS)):
        return "other"
    return "none"


def _sector_words(tokens: Sequence[str], j: int) -> tuple[float | None, int]:
    """A direction ``front``/``back``/``left``/``right`` or a diagonal at ``tokens[j]``: (bearing, next index)."""
    first = tokens[j] if j < len(tokens) else ""
    second = tokens[j + 1] if j + 1 < len(tokens) else ""
    if first in _FRONT_BACK and second in _SIDES:
        fb, side = _FRONT_BACK[first], _SIDES[second]
    elif first in _SIDES and second in _FRONT_BACK:
        fb, side = _FRONT_BACK[second], _SIDES[first]
    elif first in _FRONT_BACK:
        return _FRONT_BACK[first], j + 1
    elif first in _SIDES:
        return _SIDES[first], j + 1
    else:
        return None, j
    return (side / 2.0 if fb == 0.0 else math.copysign(135.0, side)), j + 2


def _direction_at(tokens: Sequence[str], i: int) -> float | None:
    """The ego-relative bearing stated by a phrase starting at ``tokens[i]``, if any."""
    word, n = tokens[i], len(tokens)
    after = tokens[i + 1:i + 3]
    if word == "in" and after[:1] == ["front"]:
        if after[1:] == ["of"]:
            return 0.0 if _reference(tokens, i + 3) == "ego" else None
        return 0.0  # "the car in front"
    if word == "ahead":
        if i + 1 < n and tokens[i + 1] == "of":
            return 0.0 if _reference(tokens, i + 2) == "ego" else None
        return 0.0
    if word == "behind":
        return None if _reference(tokens, i + 1) == "other" else 180.0
    if word not in _PREPOSITIONS or i + 1 >= n or tokens[i + 1] != "the":
        return None
    if word == "to" and i > 0 and tokens[i - 1] in _MOTION_VERBS:
        return None  # "driving to the left": where it goes, not where it is
    j, ego = i + 2, False
    if tokens[j:j + 2] in (["ego", "car"], ["ego", "vehicle"]) and tokens[j + 2:j + 3] == ["s"]:
        j, ego = j + 3, True  # "to the ego car's front left"
    bearing, k = _sector_words(tokens, j)
    if bearing is None:
        return None
    while k < n and tokens[k] in _OPTIONAL_AFTER:
        k += 1
    if k < n and tokens[k] == "of":
        return bearing if not ego and _reference(tokens, k + 1) == "ego" else None
    if k < n and tokens[k] in _PLACE_NOUNS:
        return None
    return bearing


def caption_bearing(tokens: Sequence[str]) -> float | None:
    """The first ego-relative direction of the caption as a bearing in degrees, or ``None``.

    Read: ``in front of`` / ``ahead of`` / ``behind`` + the ego car; ``in|on|at|to the <d> [side|hand
    side|corner] [of the ego car]`` for ``<d>`` = front, back / rear, left, right or a diagonal
    (``front left``, ``left front``, ``back right``, ``rear left``...); bare ``ahead`` and ``behind``.
    Skipped: a phrase relative to anything but the ego car (``to the left of the truck``, ``on the right
    side of the road``, ``behind it``), a side naming a place (``in the left lane``) and ``to the <d>``
    after a motion verb (``driving to the left``).
    """
    for i, token in enumerate(tokens):
        if token in _DIRECTION_STARTS:
            bearing = _direction_at(tokens, i)
            if bearing is not None:
                return bearing
    return None


# --------------------------------------------------------------------------------------- distance
def _distance_at(tokens: Sequence[str], i: int) -> float | None:
    if not re.fullmatch(r"\d+(?:\.\d+)?", tokens[i]) or i + 1 >= len(tokens) or tokens[i + 1] not in _METRE_UNITS:
        return None
    if i > 0 and tokens[i - 1] in _BOUND_WORDS:
        return None  # "within 10 m", "more than 5 meters": a bound, not a distance
    rest = tokens[i + 2:]
    if rest and (rest[0] in _SIZE_WORDS or (rest[0] == "in" and rest[1:2] and rest[1] in _DIMENSIONS)):
        return None  # "12 meters long", "2 m in width", "10 m/s"
    window: list[str] = []
    for token in rest[:8]:
        if token in _PUNCT:
            break
        window.append(token)
    for k, token in enumerate(window):
        if token in ("from", "of", "behind"):
            ref = _reference(window, k + 1)
            if ref == "other" or (token == "of" and ref != "ego"):
                return None  # "3 meters from the curb", "2 m behind the truck"
            break
    return float(tokens[i])


def caption_distance(tokens: Sequence[str]) -> float | None:
    """The first distance the caption states in metres, or ``None``.

    Read: a number in digits followed by ``m`` / ``meter(s)`` / ``metre(s)`` (``12 m``, ``12m``, ``about
    12.5 meters away``, ``15 meters behind the ego car``). Skipped: sizes (``12 meters long``, ``2 m in
    width``), speeds (``10 m/s``), bounds (``within 10 m``, ``more than 5 meters``) and distances from
    anything but the ego car (``3 meters from the curb``).
    """
    for i, token in enumerate(tokens):
        if token[0].isdigit():
            distance = _distance_at(tokens, i)
            if distance is not None:
                return distance
    return None


# --------------------------------------------------------------------------------------- checks
def bearing_agrees(stated: float, x: float, y: float, angle_tolerance: float = 22.5) -> bool:
    """Whether a box centre ``(x, y)`` lies in the 45° sector around ``stated`` widened by ``angle_tolerance``.

    Example:
        >>> bearing_agrees(45.0, 10.0, 0.5), bearing_agrees(45.0, 10.0, -0.5)  # 2.9° and -2.9°: front
        (True, False)
    """
    bearing = math.degrees(math.atan2(y, x))
    gap = abs((bearing - stated + 180.0) % 360.0 - 180.0)
    return gap <= 22.5 + angle_tolerance + 1e-9


def distance_agrees(stated: float, x: float, y: float, abs_tol: float = 2.0, rel_tol: float = 0.2) -> bool:
    """Whether ``|stated − hypot(x, y)| <= max(abs_tol, rel_tol · hypot(x, y))``."""
    actual = math.hypot(x, y)
    return abs(stated - actual) <= max(abs_tol, rel_tol * actual) + 1e-9


def check_coherence_options(angle_tolerance: float, distance_abs_tol: float, distance_rel_tol: float) -> None:
    """Refuse tolerances outside their range (an angle in [0, 157.5], distances >= 0).

    Raises:
        MTAConfigError: naming the argument at fault.
    """
    for name, value, high in (("angle_tolerance", angle_tolerance, 157.5), ("distance_abs_tol", distance_abs_tol,
                                                                            math.inf),
                              ("distance_rel_tol", distance_rel_tol, math.inf)):
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= high:
            raise MTAConfigError(f"Expected `{name}` to be a number in [0, {high}], got {value!r}")


def _sample_fields(pred: Any, i: int) -> tuple[torch.Tensor, list[int], list[str]]:
    if not isinstance(pred, Mapping):
        raise DataFormatError(f"Expected `preds[{i}]` to be a dict with 'boxes', 'labels', 'captions', got "
                              f"{type(pred).__name__}")
    missing = [k for k in ("boxes", "labels", "captions") if k not in pred]
    if missing:
        raise DataFormatError(f"Expected `preds[{i}]` to have 'boxes', 'labels' and 'captions', missing {missing}")
    boxes = torch.as_tensor(pred["boxes"]).detach().to("cpu", torch.float64)
    if boxes.ndim != 2 or boxes.shape[1] < 7 or not torch.isfinite(boxes[:, :2]).all():
        raise DataFormatError(f"Expected `preds[{i}]['boxes']` to be finite decoded boxes [K, 9], got "
                              f"{tuple(boxes.shape)}")
    labels_t = torch.as_tensor(pred["labels"]).detach().cpu().reshape(-1)
    if labels_t.is_floating_point() or labels_t.is_complex() or labels_t.dtype == torch.bool:
        raise DataFormatError(f"Expected `preds[{i}]['labels']` to be integer class indices, got {labels_t.dtype}")
    labels = labels_t.tolist()
    bad = [v for v in labels if not 0 <= v < len(DETECTION_CLASSES)]
    if bad:
        raise DataFormatError(f"Expected `preds[{i}]['labels']` to be indices into DETECTION_CLASSES "
                              f"(0..{len(DETECTION_CLASSES) - 1}), got {bad[:5]}")
    captions = pred["captions"]
    if isinstance(captions, str) or not isinstance(captions, Sequence):
        raise DataFormatError(f"Expected `preds[{i}]['captions']` to be a list of strings, got "
                              f"{type(captions).__name__}")
    if not len(boxes) == len(labels) == len(captions):
        raise DataFormatError(f"Expected `preds[{i}]` to have one label and one caption per box, got "
                              f"{len(boxes)} boxes, {len(labels)} labels and {len(captions)} captions")
    for k, caption in enumerate(captions):
        if not isinstance(caption, str):
            raise DataFormatError(f"Expected `preds[{i}]['captions'][{k}]` to be a string, got {caption!r:.80}")
    return boxes, labels, list(captions)


def coherence_counts(preds: Sequence[Mapping], angle_tolerance: float = 22.5, distance_abs_tol: float = 2.0,
                     distance_rel_tol: float = 0.2) -> dict[str, int]:
    """Checkable and agreeing captions per fact: ``{"class_checked", "class_agree", ..., "captions"}``.

    Raises:
        DataFormatError: naming the sample and field at fault.
    """
    if isinstance(preds, Mapping) or not isinstance(preds, Sequence):
        raise DataFormatError(f"Expected `preds` to be a list of per-sample dicts, got {type(preds).__name__}")
    counts = dict.fromkeys([f"{f}_{s}" for f in FACTS for s in ("checked", "agree")] + ["captions"], 0)
    for i, pred in enumerate(preds):
        boxes, labels, captions = _sample_fields(pred, i)
        for (x, y), label, caption in zip(boxes[:, :2].tolist(), labels, captions):
            facts = parse_caption(caption)
            counts["captions"] += 1
            if facts.label is not None:
                counts["class_checked"] += 1
                counts["class_agree"] += facts.label == DETECTION_CLASSES[label]
            if facts.bearing is not None:
                counts["direction_checked"] += 1
                counts["direction_agree"] += bearing_agrees(facts.bearing, x, y, angle_tolerance)
            if facts.distance is not None:
                counts["distance_checked"] += 1
                counts["distance_agree"] += distance_agrees(facts.distance, x, y, distance_abs_tol, distance_rel_tol)
    return counts


def coherence_values(counts: Mapping[str, int | torch.Tensor],
                     device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
    """The keys of :data:`COHERENCE_METRICS` from :func:`coherence_counts`, as 0-d float64 tensors."""
    values: dict[str, float] = {}
    for fact in FACTS:
        checked = int(counts[f"{fact}_checked"])
        values[f"coherence/{fact}"] = int(counts[f"{fact}_agree"]) / checked if checked else math.nan
    for fact in FACTS:
        values[f"coherence/{fact}_count"] = float(int(counts[f"{fact}_checked"]))
    values["coherence/captions"] = float(int(counts["captions"]))
    return {k: torch.tensor(v, dtype=torch.float64, device=device) for k, v in values.items()}


def caption_coherence(preds: Sequence[Mapping], targets: Sequence[Mapping] | None = None,
                      angle_tolerance: float = 22.5, distance_abs_tol: float = 2.0,
                      distance_rel_tol: float = 0.2) -> dict[str, torch.Tensor]:
    """Class, direction and distance coherence of the captioned predictions (the module docstring says how).

    Args:
        preds: per sample ``{"boxes": [K, 9] decoded ego-frame boxes, "labels": [K] int indices into
            DETECTION_CLASSES, "captions": list[str] (K), ...}``; other keys (``det_*``) are ignored.
        targets: accepted for the metrics' common signature and not used.
        angle_tolerance: degrees beyond the stated 45° sector's edges still taken as agreeing.
        distance_abs_tol: metres; a stated distance agrees within ``max(distance_abs_tol,
            distance_rel_tol · range)`` of the box range.
        distance_rel_tol: relative part of that tolerance.

    Returns:
        The keys of :data:`COHERENCE_METRICS` as 0-d float64 tensors (the fractions NaN when no caption
        is checkable).

    Raises:
        MTAConfigError: for a tolerance out of range.
        DataFormatError: naming the sample and field at fault.
    """
    check_coherence_options(angle_tolerance, distance_abs_tol, distance_rel_tol)
    if targets is not None and len(targets) != len(preds):
        raise DataFormatError(f"Expected as many `preds` as `targets`, got {len(preds)} and {len(targets)}")
    return coherence_values(coherence_counts(preds, angle_tolerance, distance_abs_tol, distance_rel_tol))
