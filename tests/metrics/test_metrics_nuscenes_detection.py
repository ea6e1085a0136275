"""NuScenesDetection against nuscenes-devkit 1.2.0 on the same in-memory boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.metrics import NuScenesDetection
from mta_plugin.metrics.functional import class_groups, nuscenes_detection, scene_conditions
from tests.metrics._metrics_helpers import random_scene

pytest.importorskip("nuscenes.eval.detection.algo", reason="nuscenes-devkit 1.2.0 is the detection reference")
from benchmarks._reference import devkit_detection  # noqa: E402


def _assert_same(ours: dict, ref: dict, tol: float = 1e-6) -> None:
    for key, value in ref.items():
        if math.isnan(value):
            assert math.isnan(ours[key]), key
        else:
            assert ours[key] == pytest.approx(value, abs=tol), key


def _scenes(seed: int, n: int, max_gt: int = 40, max_pred: int = 120):
    rng = np.random.default_rng(seed)
    pairs = [random_scene(rng, int(rng.integers(0, max_gt)), int(rng.integers(0, max_pred))) for _ in range(n)]
    return [p for p, _ in pairs], [t for _, t in pairs]


def test_the_default_settings_are_the_devkits_detection_cvpr_2019():
    """The package's defaults against the devkit's own config (the parity tests below evaluate the reference
    with that config, not with the package's settings)."""
    from nuscenes.eval.detection.config import config_factory

    from mta_plugin.metrics.functional.nuscenes_detection import DetectionConfig

    devkit, ours = config_factory("detection_cvpr_2019"), DetectionConfig()
    assert devkit.dist_fcn == "center_distance"
    assert dict(ours.class_range) == devkit.class_range and list(ours.class_range) == list(devkit.class_range)
    assert list(ours.dist_ths) == devkit.dist_ths and ours.dist_th_tp == devkit.dist_th_tp
    assert (ours.min_recall, ours.min_precision) == (devkit.min_recall, devkit.min_precision)
    assert ours.max_boxes_per_sample == devkit.max_boxes_per_sample
    assert ours.mean_ap_weight == devkit.mean_ap_weight


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_scenes_equal_the_devkit(seed):
    preds, targets = _scenes(seed, 30)
    ours = nuscenes_detection(preds, targets)
    ref = devkit_detection(preds, targets)
    _assert_same(ours, ref)
    assert 0.02 < ours["mAP"] < 0.9  # a scene where matching really happens


def test_edge_cases_equal_the_devkit():
    preds, targets = _scenes(4, 12)
    car, cone = DETECTION_CLASSES.index("car"), DETECTION_CLASSES.index("traffic_cone")
    barrier = DETECTION_CLASSES.index("barrier")
    limit = torch.tensor([[30.0, 40.0, 0, 2, 4, 1.5, 0, 0, 0],      # car exactly at 50 m: out
                          [29.9, 40.0, 0, 2, 4, 1.5, 0, 0, 0],      # just inside
                          [18.0, 24.0, 0, 0.5, 0.5, 1, 0, 0, 0]], dtype=torch.float64)  # cone at 30 m: out
    targets[0] = {"boxes": limit, "labels": torch.tensor([car, car, cone])}
    preds[0] = {"boxes": limit.clone(), "scores": torch.tensor([0.9, 0.8, 0.7], dtype=torch.float64),
                "labels": torch.tensor([car, car, cone])}
    # duplicates, yaw near +-pi, and a barrier flipped by pi (period pi: no orientation error)
    gt = torch.tensor([[5.0, 5, 0, 2, 4, 1.5, math.pi - 1e-7, 1, 0], [8.0, -3, 0, 2, 0.5, 1, 0.3, 0, 0]],
                      dtype=torch.float64)
    pb = torch.stack([gt[0], gt[0], gt[1]]).clone()
    pb[0, 6], pb[1, 6], pb[2, 6] = -math.pi + 1e-7, -math.pi + 2e-7, 0.3 + math.pi
    targets[1] = {"boxes": gt, "labels": torch.tensor([car, barrier])}
    preds[1] = {"boxes": pb, "scores": torch.tensor([0.6, 0.6, 0.5], dtype=torch.float64),
                "labels": torch.tensor([car, car, barrier])}
    preds[2] = {"boxes": torch.zeros(0, 9), "scores": torch.zeros(0), "labels": torch.zeros(0, dtype=torch.long)}
    targets[3]["num_pts"] = torch.zeros(len(targets[3]["labels"]), dtype=torch.long)  # all dropped
    ours, ref = nuscenes_detection(preds, targets), devkit_detection(preds, targets)
    _assert_same(ours, ref)


def test_no_predictions_at_all_and_a_class_without_ground_truth():
    _, targets = _scenes(5, 6)
    empty = [{"boxes": torch.zeros(0, 9), "scores": torch.zeros(0), "labels": torch.zeros(0, dtype=torch.long)}
             for _ in targets]
    ours = nuscenes_detection(empty, targets)
    _assert_same(ours, devkit_detection(empty, targets))
    assert ours["mAP"] == 0.0 and ours["NDS"] == 0.0
    preds, targets = _scenes(6, 8)
    bus = DETECTION_CLASSES.index("bus")
    for t in targets:
        keep = t["labels"] != bus
        t.update({k: v[keep] for k, v in t.items()})
    ours = nuscenes_detection(preds, targets)
    _assert_same(ours, devkit_detection(preds, targets))
    assert ours["AP/bus"] == 0.0 and ours["ATE/bus"] == 1.0


def test_metric_in_batches_with_breakdowns_equals_devkit_on_each_subset():
    preds, targets = _scenes(7, 24)
    conditions = [("sunny", "day"), ("rainy", "day"), ("sunny", "night"), ("rainy", "night")]
    for i, t in enumerate(targets):
        t["meta"] = dict(zip(("weather", "time_of_day"), conditions[i % 4]))
    freqs = {"car": 0.43, "pedestrian": 0.21, "barrier": 0.13, "traffic_cone": 0.08, "truck": 0.08,
             "trailer": 0.02, "bus": 0.015, "construction_vehicle": 0.013, "motorcycle": 0.011, "bicycle": 0.01}
    metric = NuScenesDetection(class_frequencies=freqs)
    for start in range(0, 24, 5):
        metric.update(preds[start:start + 5], targets[start:start + 5])
    ours = metric.compute()
    _assert_same(ours, devkit_detection(preds, targets))
    for key, wanted in (("weather", "rainy"), ("weather", "sunny"), ("time_of_day", "night"), ("time_of_day", "day")):
        idx = [i for i, t in enumerate(targets) if t["meta"][key] == wanted]
        ref = devkit_detection([preds[i] for i in idx], [targets[i] for i in idx])
        assert ours[f"mAP/{wanted}"] == pytest.approx(ref["mAP"], abs=1e-6)
        assert ours[f"NDS/{wanted}"] == pytest.approx(ref["NDS"], abs=1e-6)
    groups = class_groups(freqs)
    assert groups == {"rare": ["construction_vehicle", "bus", "motorcycle", "bicycle"],
                      "common": ["truck", "trailer", "barrier", "traffic_cone"], "frequent": ["car", "pedestrian"]}
    for name, classes in groups.items():
        assert ours[f"mAP/{name}"] == pytest.approx(np.mean([ours[f"AP/{c}"] for c in classes]), abs=1e-12)


def test_plots_are_written_as_png(tmp_path):
    preds, targets = _scenes(8, 4)
    metric = NuScenesDetection()
    metric.update(preds, targets)
    metric.compute()
    paths = metric.save_plots(tmp_path / "plots")
    assert [p.name for p in paths] == ["pr_curves.png", "class_metrics.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig, ax = metric.plot()
    assert len(ax.patches) == 6 * len(DETECTION_CLASSES)
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == ["class_metrics.png", "pr_curves.png"]


def test_scene_conditions_from_descriptions():
    assert scene_conditions("Night, rain, parking lot") == {"weather": "rainy", "time_of_day": "night"}
    assert scene_conditions("Wait at intersection, peds, bicycle") == {"weather": "sunny", "time_of_day": "day"}
    assert scene_conditions("Rainy, nightly")["weather"] == "rainy"


def test_bad_inputs_are_named():
    preds, targets = _scenes(9, 2)
    bad = dict(preds[1], labels=preds[1]["labels"] + 20)
    with pytest.raises(DataFormatError, match=r"preds\[1\]\['labels'\]"):
        nuscenes_detection([preds[0], bad], targets)
    many = {"boxes": torch.rand(501, 9) + 0.5, "scores": torch.rand(501), "labels": torch.zeros(501, dtype=torch.long)}
    with pytest.raises(DataFormatError, match="at most 500"):
        nuscenes_detection([many], [targets[0]])
    with pytest.raises(DataFormatError, match="weather"):
        nuscenes_detection(preds[:1], [dict(targets[0], meta={"weather": "snowy"})])
    with pytest.raises(DataFormatError, match="'scores'"):
        nuscenes_detection([{"boxes": torch.zeros(0, 9), "labels": torch.zeros(0)}], targets[:1])
    with pytest.raises(MTAConfigError, match="class_frequencies"):
        NuScenesDetection(class_frequencies={"spaceship": 1.0})
