"""CaptionCoherence: hand-computed cases, TOD3Cap-style sentences, sector borders, the synthetic captions, DDP."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.data.synthetic.captions import direction_phrase, object_captions
from mta_plugin.data.synthetic.scenes import sample_scene
from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.metrics import COHERENCE_METRICS, CaptionCoherence
from mta_plugin.metrics.functional import caption_coherence, parse_caption
from mta_plugin.metrics.functional.coherence import CLASS_SYNONYMS, bearing_agrees, distance_agrees


def _box(x: float, y: float) -> list[float]:
    return [x, y, 0.8, 1.9, 4.5, 1.6, 0.0, 0.0, 0.0]


def _pred(rows: list[tuple[float, float, str, str]]) -> dict:
    """One sample from (x, y, class name, caption) rows."""
    return {"boxes": torch.tensor([_box(x, y) for x, y, _, _ in rows], dtype=torch.float32).reshape(-1, 9),
            "labels": torch.tensor([DETECTION_CLASSES.index(c) for _, _, c, _ in rows], dtype=torch.long),
            "captions": [text for *_, text in rows]}


def _values(result: dict) -> dict[str, float]:
    return {k: float(v) for k, v in result.items()}


def _assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b) == set(COHERENCE_METRICS)
    for key in a:
        assert (math.isnan(a[key]) and math.isnan(b[key])) or a[key] == b[key], key


# ------------------------------------------------------------------------------------ hand-computed
def test_three_of_four_coherent_is_three_quarters():
    preds = [_pred([(10.0, 0.0, "car", "A moving car about 10 meters away in front of the ego car."),
                    (0.0, 12.0, "pedestrian", "A pedestrian about 12 meters away to the left of the ego car.")]),
             _pred([(-20.0, 0.0, "truck", "A parked truck about 20 meters away behind the ego car."),
                    (0.0, -6.0, "pedestrian", "A moving car about 30 meters away in front of the ego car.")])]
    got = _values(caption_coherence(preds))
    assert got == {"coherence/class": 0.75, "coherence/direction": 0.75, "coherence/distance": 0.75,
                   "coherence/class_count": 4.0, "coherence/direction_count": 4.0, "coherence/distance_count": 4.0,
                   "coherence/captions": 4.0}


def test_counts_only_checkable_captions():
    preds = [_pred([(5.0, 5.0, "car", "A car."),  # class only: agrees
                    (5.0, 5.0, "bus", "It is in the front left of the ego car."),  # direction only: agrees
                    (5.0, -5.0, "bus", "It is about 40 meters away."),  # distance only: 7.07 m, wrong
                    (5.0, 5.0, "barrier", "Something over there."),  # nothing
                    (5.0, 5.0, "barrier", "")])]  # nothing
    got = _values(caption_coherence(preds))
    assert got == {"coherence/class": 1.0, "coherence/direction": 1.0, "coherence/distance": 0.0,
                   "coherence/class_count": 1.0, "coherence/direction_count": 1.0, "coherence/distance_count": 1.0,
                   "coherence/captions": 5.0}


@pytest.mark.filterwarnings("ignore:The ``compute`` method of metric CaptionCoherence was called before")
def test_nothing_checkable_is_nan_with_zero_counts():
    for preds in ([], [_pred([])], [_pred([(1.0, 2.0, "car", "the thing is over there")])]):
        got = _values(caption_coherence(preds))
        assert all(math.isnan(got[f"coherence/{f}"]) for f in ("class", "direction", "distance"))
        assert got["coherence/class_count"] == got["coherence/direction_count"] == got["coherence/distance_count"] == 0
    metric = CaptionCoherence()
    assert math.isnan(float(metric.compute()["coherence/class"])) and float(metric.compute()["coherence/captions"]) == 0


def test_the_demo_pedestrian_captioned_a_moving_car_is_incoherent():
    got = _values(caption_coherence([_pred([(8.0, 3.0, "pedestrian", "a moving car")])]))
    assert (got["coherence/class"], got["coherence/class_count"]) == (0.0, 1.0)
    assert got["coherence/direction_count"] == got["coherence/distance_count"] == 0.0


# ------------------------------------------------------------------------------------ the parser
@pytest.mark.parametrize(("caption", "label", "bearing", "distance"), [
    ("A white sedan parked on the right side of the road, about 15 meters behind the ego car.", "car", 180.0, 15.0),
    ("A pedestrian walking on the sidewalk to the front left of the ego car", "pedestrian", 45.0, None),
    ("A black SUV driving in the same direction as the ego car, 20 m ahead.", "car", 0.0, 20.0),
    ("A man in a red shirt standing on the left, about 8 meters away from the ego car.", "pedestrian", 90.0, 8.0),
    ("A parked truck at the back right of the ego car, roughly 25m away.", "truck", -135.0, 25.0),
    ("Traffic cones lining the road to the rear left.", "traffic_cone", 135.0, None),
    ("A woman riding a scooter in front of the ego car.", "motorcycle", 0.0, None),
    ("A cyclist on the right-hand side, 6.5 metres away.", "bicycle", -90.0, 6.5),
    ("A construction worker standing next to an excavator behind the ego car", "pedestrian", 180.0, None),
    ("An excavator parked near the construction site, 30 meters to the front right.", "construction_vehicle",
     -45.0, 30.0),
    ("A jersey barrier on the left side of the road.", "barrier", None, None),
    ("A bus 12 meters long driving to the left.", "bus", None, None),
    ("A car next to a truck, 10 m/s.", "car", None, None),
    ("Some people near the bus stop in front of the ego car.", "pedestrian", 0.0, None),
    ("A car parked behind the truck, 3 meters from the curb.", "car", None, None),
    ("A trailer in the left lane, within 10 m of the ego car.", "trailer", None, None),
    ("The ego car is waiting at the pedestrian crossing.", None, None, None),
    ("A vehicle far away.", None, None, None),
    ("Scars and carpets.", None, None, None),
])
def test_tod3cap_style_sentences_parse(caption, label, bearing, distance):
    facts = parse_caption(caption)
    assert (facts.label, facts.bearing, facts.distance) == (label, bearing, distance)


def test_every_synonym_and_its_plural_names_its_class():
    for label, phrases in CLASS_SYNONYMS.items():
        for phrase in phrases:
            assert parse_caption(f"A {phrase} near the road.").label == label, phrase
    assert parse_caption("Two buses and a lorry.").label == "bus"
    assert parse_caption("Three lorries and a bus.").label == "truck"
    assert parse_caption("Several children crossing.").label == "pedestrian"


def test_the_first_named_class_is_the_subject():
    preds = [_pred([(5.0, 0.0, "car", "A car next to a truck."), (5.0, 0.0, "truck", "A car next to a truck."),
                    (5.0, 0.0, "bicycle", "A man riding a bicycle."),
                    (5.0, 0.0, "pedestrian", "A man walking past a parked bicycle.")])]
    got = _values(caption_coherence(preds))
    assert (got["coherence/class"], got["coherence/class_count"]) == (0.75, 4.0)


def test_every_direction_phrase_parses_to_its_own_sector():
    phrases = set()
    for k in range(8):
        centre = 45.0 * k if k <= 4 else 45.0 * k - 360.0  # in (-180, 180]
        theta = math.radians(45.0 * k)
        phrase = direction_phrase(10 * math.cos(theta), 10 * math.sin(theta))
        phrases.add(phrase)
        for template in ("A car {}.", "It is {}.", "A car about 12 meters away {}, driving to the left."):
            assert parse_caption(template.format(phrase)).bearing == centre, (template, phrase)
    assert len(phrases) == 8


def test_sector_borders_do_not_flip():
    # "in the front left": centre 45°, agrees within ±45° by default (the sector ± 22.5° beyond each edge)
    for degrees, expected in ((44.0, True), (46.0, True), (22.0, True), (23.0, True), (1.0, True), (0.0, True),
                              (89.0, True), (-1.0, False), (91.0, False), (180.0, False)):
        x, y = 10 * math.cos(math.radians(degrees)), 10 * math.sin(math.radians(degrees))
        assert bearing_agrees(45.0, x, y) is expected, degrees
    # a box on direction_phrase's 22.5° border: either neighbour's phrase agrees, the next one does not
    x, y = 10 * math.cos(math.radians(22.5)), 10 * math.sin(math.radians(22.5))
    assert bearing_agrees(0.0, x, y) and bearing_agrees(45.0, x, y) and not bearing_agrees(90.0, x, y)
    # the back sector wraps at ±180°
    assert bearing_agrees(180.0, -10.0, 0.1) and bearing_agrees(180.0, -10.0, -0.1)
    assert not bearing_agrees(45.0, 10.0, 0.5, angle_tolerance=0.0)  # 2.9°: out of [22.5, 67.5]


def test_distance_tolerance_is_absolute_or_relative():
    assert distance_agrees(12.0, 10.0, 0.0) and not distance_agrees(12.1, 10.0, 0.0)  # max(2, 2) at 10 m
    assert distance_agrees(36.0, 30.0, 0.0) and not distance_agrees(36.5, 30.0, 0.0)  # 20 % of 30 m
    assert distance_agrees(1.0, 0.0, 2.9)
    captions = [_pred([(30.0, 0.0, "car", "A car about 36 meters away.")])]
    assert float(caption_coherence(captions)["coherence/distance"]) == 1.0
    assert float(caption_coherence(captions, distance_rel_tol=0.1)["coherence/distance"]) == 0.0
    assert float(caption_coherence(captions, distance_abs_tol=6.0, distance_rel_tol=0.0)["coherence/distance"]) == 1.0


# ------------------------------------------------------------------------------------ synthetic captions
def _synthetic_preds(seed: int, scenes: int = 6) -> list[dict]:
    rng = np.random.default_rng(seed)
    preds = []
    for index in range(scenes):
        scene = sample_scene(rng, index, num_samples=3, num_objects=25, weather="sunny", time_of_day="day")
        for sample in range(scene.num_samples):
            boxes = scene.ego_boxes(sample)
            keep = [i for i, obj in enumerate(scene.objects) if obj.kind.detection is not None]
            for key in ("final_caption", "depth_caption", "localization_caption", "attribute_caption"):
                preds.append({
                    "boxes": torch.from_numpy(boxes[keep]),
                    "labels": torch.tensor([DETECTION_CLASSES.index(scene.objects[i].kind.detection) for i in keep]),
                    "captions": [object_captions(scene.objects[i], boxes[i])[key] for i in keep],
                })
    return preds


def test_the_synthetic_captions_of_the_gt_are_fully_coherent():
    preds = _synthetic_preds(0)
    got = _values(caption_coherence(preds))
    assert got["coherence/class"] == got["coherence/direction"] == got["coherence/distance"] == 1.0
    finals = got["coherence/captions"] / 4  # final, depth, localization, attribute captions of every object
    assert finals > 300
    assert got["coherence/class_count"] == 2 * finals  # final and attribute captions name the class
    assert got["coherence/direction_count"] == 2 * finals  # final and localization captions
    assert got["coherence/distance_count"] == 2 * finals  # final and depth captions
    # and with no tolerance at all on the direction: the synthetic phrases are the box's own sectors
    assert float(caption_coherence(preds, angle_tolerance=0.0)["coherence/direction"]) == 1.0


def test_shuffled_synthetic_captions_are_not_coherent():
    preds = _synthetic_preds(1, scenes=3)[::4]  # final captions
    for pred in preds:
        pred["captions"] = pred["captions"][1:] + pred["captions"][:1]
    got = _values(caption_coherence(preds))
    assert got["coherence/direction"] < 0.6 and got["coherence/distance"] < 0.5 and got["coherence/class"] < 0.5


# ------------------------------------------------------------------------------------ class vs functional, DDP
def test_the_metric_equals_the_functional_twin_over_batches():
    preds = _synthetic_preds(2, scenes=2)
    for pred in preds[::3]:  # some incoherent ones
        pred["labels"] = (pred["labels"] + 1) % len(DETECTION_CLASSES)
    metric = CaptionCoherence(angle_tolerance=10.0)
    for start in range(0, len(preds), 5):
        metric.update(preds[start:start + 5], [{}] * len(preds[start:start + 5]))
    result = metric.compute()
    assert all(isinstance(v, torch.Tensor) and v.ndim == 0 and v.dtype == torch.float64 for v in result.values())
    expected = caption_coherence(preds, angle_tolerance=10.0)
    assert all(isinstance(v, torch.Tensor) and v.ndim == 0 for v in expected.values())
    _assert_same(_values(result), _values(expected))
    assert 0.0 < float(result["coherence/class"]) < 1.0


def test_merged_states_equal_one_instance_seeing_everything():
    preds = _synthetic_preds(3, scenes=2)
    for pred in preds[::2]:
        pred["boxes"] = pred["boxes"].flip(0)
    half = len(preds) // 3
    whole, first, second, empty = CaptionCoherence(), CaptionCoherence(), CaptionCoherence(), CaptionCoherence()
    whole.update(preds, None)
    first.update(preds[:half], None)
    second.update(preds[half:], None)
    first.merge_state(second)
    first.merge_state(empty)  # a rank that saw nothing
    _assert_same(_values(first.compute()), _values(whole.compute()))


class _Gather:
    """A ``dist_sync_fn``: every rank's copy of the state being gathered (torchmetrics gathers in state order)."""

    def __init__(self) -> None:
        self.states: list[dict[str, torch.Tensor]] = []
        self.rank, self.calls = 0, 0

    def __call__(self, tensor: torch.Tensor, group=None) -> list[torch.Tensor]:
        name = list(self.states[self.rank])[self.calls]
        self.calls += 1
        assert torch.equal(tensor, self.states[self.rank][name]), name
        return [state[name].clone() for state in self.states]


@pytest.mark.filterwarnings("ignore:The ``compute`` method of metric CaptionCoherence was called before")
def test_a_gathered_sync_equals_one_instance_seeing_everything():
    # compute() syncs through torchmetrics' own path (dist_sync_fn / distributed_available_fn), each rank
    # receiving the three ranks' states as torch.distributed's all_gather would give them
    preds = _synthetic_preds(4, scenes=2)
    gather = _Gather()
    ranks = [CaptionCoherence(dist_sync_fn=gather, distributed_available_fn=lambda: True) for _ in range(3)]
    ranks[0].update(preds[:7], None)
    ranks[1].update(preds[7:], [{}] * len(preds[7:]))  # ranks[2] saw nothing
    gather.states = [{name: getattr(m, name).clone() for name in m._reductions} for m in ranks]
    whole = CaptionCoherence()
    whole.update(preds, None)
    expected = _values(whole.compute())
    assert expected["coherence/captions"] > 0
    for r, metric in enumerate(ranks):
        gather.rank, gather.calls = r, 0
        _assert_same(_values(metric.compute()), expected)
        assert gather.calls == 7
        assert int(metric.captions) == int(gather.states[r]["captions"])  # unsynced again after compute


# ------------------------------------------------------------------------------------ bad input
def test_bad_input_names_the_field_at_fault():
    good = _pred([(1.0, 2.0, "car", "a car"), (3.0, 4.0, "bus", "a bus")])
    with pytest.raises(DataFormatError, match=r"`preds\[1\]` to have one label and one caption per box.*2 boxes, "
                                              r"2 labels and 1 captions"):
        caption_coherence([good, {**good, "captions": ["a car"]}])
    with pytest.raises(DataFormatError, match=r"`preds\[0\]` to have one label.*2 boxes, 3 labels"):
        CaptionCoherence().update([{**good, "labels": torch.tensor([0, 1, 2])}], [{}])
    with pytest.raises(DataFormatError, match=r"`preds\[0\]\['labels'\]` to be indices into DETECTION_CLASSES "
                                              r"\(0\.\.9\), got \[10\]"):
        caption_coherence([{**good, "labels": torch.tensor([0, 10])}])
    with pytest.raises(DataFormatError, match=r"got \[-1\]"):
        caption_coherence([{**good, "labels": torch.tensor([-1, 0])}])
    with pytest.raises(DataFormatError, match=r"`preds\[0\]\['labels'\]` to be integer class indices"):
        caption_coherence([{**good, "labels": torch.tensor([0.0, 1.0])}])
    with pytest.raises(DataFormatError, match=r"`preds\[0\]\['boxes'\]` to be finite decoded boxes \[K, 9\]"):
        caption_coherence([{**good, "boxes": torch.zeros(2, 3)}])
    with pytest.raises(DataFormatError, match=r"`preds\[0\]\['captions'\]\[1\]` to be a string"):
        caption_coherence([{**good, "captions": ["a car", None]}])
    with pytest.raises(DataFormatError, match=r"`preds\[0\]\['captions'\]` to be a list of strings"):
        caption_coherence([{**good, "captions": "a car"}])
    with pytest.raises(DataFormatError, match=r"`preds\[0\]` to have 'boxes', 'labels' and 'captions', "
                                              r"missing \['labels'\]"):
        caption_coherence([{"boxes": good["boxes"], "captions": good["captions"]}])
    with pytest.raises(DataFormatError, match="as many `preds` as `targets`"):
        CaptionCoherence().update([good], [{}, {}])
    with pytest.raises(MTAConfigError, match="`angle_tolerance`"):
        CaptionCoherence(angle_tolerance=-1.0)
    with pytest.raises(MTAConfigError, match="`distance_rel_tol`"):
        caption_coherence([good], distance_rel_tol=float("nan"))


def test_det_keys_are_not_read():
    pred = _pred([(10.0, 0.0, "car", "A car in front of the ego car.")])
    pred.update(det_boxes=torch.zeros(3, 9), det_labels=torch.tensor([8, 8, 8]), det_scores=torch.ones(3))
    got = _values(caption_coherence([pred]))
    assert (got["coherence/class"], got["coherence/direction"], got["coherence/captions"]) == (1.0, 1.0, 1.0)


def test_the_doctests_run():
    import doctest

    from mta_plugin.metrics import coherence
    from mta_plugin.metrics.functional import coherence as functional_coherence

    for module in (coherence, functional_coherence):
        result = doctest.testmod(module)
        assert result.failed == 0 and result.attempted > 0, module.__name__
