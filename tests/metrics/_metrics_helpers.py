"""Helpers of the metrics tests: random scenes and captions (values drawn, never expected).

Named uniquely (tests/ has no packages) and imported by the test modules; fixtures live
in conftest.py, which no test module imports.
"""

from __future__ import annotations

import random
import shutil

import numpy as np
import pytest
import torch

from mta_plugin.boxes import ATTRIBUTES, DETECTION_CLASSES

needs_java = pytest.mark.skipif(shutil.which("java") is None,
                                reason="no Java runtime: the PTB and METEOR jars cannot run")

_CLASS_ATTRS = {
    "car": (5, 6, 7), "truck": (5, 6, 7), "bus": (5, 6, 7), "trailer": (5, 6, 7),
    "construction_vehicle": (5, 6, 7), "motorcycle": (0, 1), "bicycle": (0, 1),
    "pedestrian": (2, 3, 4), "barrier": (), "traffic_cone": (),
}
assert all(ATTRIBUTES[i] for attrs in _CLASS_ATTRS.values() for i in attrs)


def random_scene(rng: np.random.Generator, num_gt: int, num_pred: int, extent: float = 55.0,
                 class_weights: np.ndarray | None = None) -> tuple[dict, dict]:
    """One sample: ground truth, and predictions that are noisy copies or clutter."""
    weights = class_weights if class_weights is not None else np.ones(len(DETECTION_CLASSES))
    labels = rng.choice(len(DETECTION_CLASSES), size=num_gt, p=weights / weights.sum())
    boxes = np.zeros((num_gt, 9))
    boxes[:, :2] = rng.uniform(-extent, extent, (num_gt, 2))
    boxes[:, 2] = rng.uniform(-1, 2, num_gt)
    boxes[:, 3:6] = rng.uniform(0.3, 4.0, (num_gt, 3))
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, num_gt)
    boxes[:, 7:9] = rng.normal(0, 3, (num_gt, 2))
    attrs = np.array([rng.choice(_CLASS_ATTRS[DETECTION_CLASSES[c]]) if _CLASS_ATTRS[DETECTION_CLASSES[c]]
                      and rng.random() > 0.1 else -1 for c in labels], dtype=np.int64)
    num_pts = rng.integers(0, 30, num_gt)
    copies = rng.integers(0, max(num_gt, 1), num_pred) if num_gt else np.zeros(0, np.int64)
    clutter = (rng.random(num_pred) < 0.3) | (num_gt == 0)
    p_boxes = np.zeros((num_pred, 9))
    p_labels = np.zeros(num_pred, dtype=np.int64)
    p_attrs = np.full(num_pred, -1, dtype=np.int64)
    for k in range(num_pred):
        if clutter[k]:
            p_labels[k] = rng.integers(len(DETECTION_CLASSES))
            p_boxes[k, :2] = rng.uniform(-extent, extent, 2)
            p_boxes[k, 2] = rng.uniform(-1, 2)
            p_boxes[k, 3:6] = rng.uniform(0.3, 4.0, 3)
            p_boxes[k, 6] = rng.uniform(-np.pi, np.pi)
            p_boxes[k, 7:9] = rng.normal(0, 3, 2)
        else:
            j = copies[k]
            p_labels[k] = labels[j] if rng.random() > 0.05 else rng.integers(len(DETECTION_CLASSES))
            p_boxes[k] = boxes[j]
            p_boxes[k, :2] += rng.normal(0, 1.2, 2)
            p_boxes[k, 3:6] *= rng.uniform(0.7, 1.3, 3)
            p_boxes[k, 6] += rng.normal(0, 0.4)
            p_boxes[k, 7:9] += rng.normal(0, 1, 2)
            p_attrs[k] = attrs[j] if rng.random() > 0.3 else -1
    scores = rng.random(num_pred)
    scores[rng.random(num_pred) < 0.1] = 0.5  # ties
    pred = {"boxes": torch.from_numpy(p_boxes), "scores": torch.from_numpy(scores),
            "labels": torch.from_numpy(p_labels), "attributes": torch.from_numpy(p_attrs)}
    target = {"boxes": torch.from_numpy(boxes), "labels": torch.from_numpy(labels.astype(np.int64)),
              "attributes": torch.from_numpy(attrs), "num_pts": torch.from_numpy(num_pts)}
    return pred, target


def shapely_iou(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Independent rotated 3D IoU: shapely polygons of nuScenes corners (l along heading) x height."""
    import math

    from shapely.geometry import Polygon

    def polygon(box):
        x, y, _, w, l, _, yaw = box[:7].tolist()
        local = [(l / 2, -w / 2), (l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2)]
        c, s = math.cos(yaw), math.sin(yaw)
        return Polygon([(x + u * c - v * s, y + u * s + v * c) for u, v in local])

    out = np.zeros((len(a), len(b)))
    for i, ba in enumerate(a):
        pa = polygon(ba)
        for j, bb in enumerate(b):
            inter = pa.intersection(polygon(bb)).area
            za, zb = (ba[2] - ba[5] / 2, ba[2] + ba[5] / 2), (bb[2] - bb[5] / 2, bb[2] + bb[5] / 2)
            v = inter * max(0.0, float(min(za[1], zb[1]) - max(za[0], zb[0])))
            out[i, j] = v / (float(ba[3] * ba[4] * ba[5] + bb[3] * bb[4] * bb[5]) - v)
    return out


def caption_scene(rng: np.random.Generator, captions, num_gt: int, num_pred: int) -> tuple[dict, dict]:
    """Ground-truth boxes with 1-3 reference captions each; predictions near some of them."""
    gt = np.zeros((num_gt, 9))
    gt[:, :2] = rng.uniform(-30, 30, (num_gt, 2))
    gt[:, 2] = rng.uniform(0, 1, num_gt)
    gt[:, 3:6] = rng.uniform(0.5, 4.0, (num_gt, 3))
    gt[:, 6] = rng.uniform(-np.pi, np.pi, num_gt)
    pred = np.zeros((num_pred, 9))
    for k in range(num_pred):
        if num_gt and rng.random() < 0.8:
            pred[k] = gt[rng.integers(num_gt)]
            pred[k, :2] += rng.normal(0, 0.4, 2)
            pred[k, 3:6] *= rng.uniform(0.75, 1.3, 3)
            pred[k, 6] += rng.normal(0, 0.3)
        else:
            pred[k, :2] = rng.uniform(-30, 30, 2)
            pred[k, 3:6] = rng.uniform(0.5, 4.0, 3)
    refs = [[captions() for _ in range(int(rng.integers(1, 4)))] for _ in range(num_gt)]
    return ({"boxes": torch.from_numpy(pred), "captions": [captions() for _ in range(num_pred)]},
            {"boxes": torch.from_numpy(gt), "captions": refs})


def coco_meteor_scores(meteor, hyps, refs):
    """pycocoevalcap's METEOR (corpus, per-sample) on tokenized captions."""
    gts = {i: list(r) for i, r in enumerate(refs)}
    res = {i: [h] for i, h in enumerate(hyps)}
    corpus, per_sample = meteor.compute_score(gts, res)
    return corpus, per_sample


_COLOURS = ["white", "black", "grey", "silver", "red", "dark-blue", "yellow"]
_OBJECTS = ["sedan", "SUV", "pickup truck", "bus", "trailer", "pedestrian", "cyclist", "traffic cone",
            "barrier", "motorcycle", "construction vehicle"]
_PLACES = ["in front of the ego car", "to the left-front", "behind the ego car", "on the right side",
           "at the intersection", "near the sidewalk", "in the opposite lane", "next to a parked car"]
_STATES = ["is parked", "is moving forward", "is stopped", "is walking", "is standing", "is turning left",
           "isn't moving", "can't be seen clearly", "is waiting (at a red light)"]


def caption(rng: random.Random) -> str:
    """A TOD3Cap-style caption with the punctuation such captions contain."""
    dist = rng.choice([f"{rng.randint(1, 60)}", f"{rng.uniform(1, 60):.1f}", f"{rng.uniform(1, 60):.2f}"])
    parts = [
        f"A {rng.choice(_COLOURS)} {rng.choice(_OBJECTS)} {rng.choice(_STATES)}",
        rng.choice([f"about {dist} meters away", f"{dist} m away", f"roughly {dist}m away", ""]),
        rng.choice(_PLACES),
    ]
    text = " ".join(p for p in parts if p)
    if rng.random() < 0.5:
        text += rng.choice([", and it's", "; it is", " - it is", ": the object is"]) + " " + rng.choice(
            ["moving at 2.5 m/s", "stationary", "\"slow\"", "going to turn", "30% occluded", "the 2nd one"])
    text += rng.choice([".", ".", "!", "", " ."])
    if rng.random() < 0.3:
        text += " " + rng.choice(["It's the ego car's neighbour.", "Then it stops.", "(Partly hidden.)"])
    return text


def short_sentence(rng: random.Random, vocab: list[str], max_len: int = 12, min_len: int = 0) -> str:
    return " ".join(rng.choice(vocab) for _ in range(rng.randint(min_len, max_len)))
