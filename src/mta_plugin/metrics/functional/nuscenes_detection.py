"""nuScenes detection metrics (``detection_cvpr_2019``) on in-memory boxes, vectorised.

Reproduces nuscenes-devkit 1.2.0's ``DetectionEval.evaluate`` (``accumulate``,
``calc_ap``, ``calc_tp``, ``DetectionMetrics``) on boxes already in the ego frame:

* filters as ``filter_eval_boxes``: BEV ego distance ``< class range`` for predictions and
  ground truth, ground truth with ``num_pts == 0`` dropped. The bike-rack filter needs
  the map annotations of the dataset and is not applied (filter such boxes upstream);
* greedy matching in descending score order (ties: later box first, as the devkit's
  ``sorted(...)[::-1]``), each prediction to the nearest untaken ground truth of its
  class and sample, strictly closer than the threshold (ties: first ground truth);
* the same interpolations, cumulative means and clipping, computed with the same numpy
  calls, so results agree with the devkit to floating-point round-off.

The greedy matching is sequential only within one (sample, class) group, so it runs in
rounds: round ``r`` lets every group take its ``r``-th prediction at once.

Beyond the devkit: mAP over rare/common/frequent classes (by a training-set class
frequency the caller gives) and mAP / NDS on the samples of each weather and time of
day (the paper's Table 5).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from mta_plugin.boxes import ATTRIBUTES, CLASS_RANGES, DETECTION_CLASSES
from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.metrics.functional._arrays import run_starts, scalar_tensors, sorted_unique

TP_METRICS: tuple[str, ...] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
"""True-positive error names, in the devkit's order."""
TP_METRIC_KEYS: dict[str, str] = {"trans_err": "ATE", "scale_err": "ASE", "orient_err": "AOE",
                                  "vel_err": "AVE", "attr_err": "AAE"}
"""Short names used in the result keys (``mATE`` ..., ``ATE/car`` ...)."""
WEATHERS: tuple[str, ...] = ("sunny", "rainy")
TIMES_OF_DAY: tuple[str, ...] = ("day", "night")
_NELEM = 101


@dataclass(frozen=True)
class DetectionConfig:
    """Evaluation settings; the defaults are nuScenes' ``detection_cvpr_2019``.

    Attributes:
        class_range: evaluation range per class (m), in the devkit's class order.
        dist_ths: centre-distance matching thresholds (m).
        dist_th_tp: the threshold whose matches give the TP errors.
        min_recall: recall below which precision and errors are ignored.
        min_precision: precision subtracted before averaging.
        max_boxes_per_sample: most predictions a sample may have.
        mean_ap_weight: weight of mAP in NDS.
    """

    class_range: Mapping[str, float] = field(default_factory=lambda: dict(CLASS_RANGES))
    dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: int = 5

    def __post_init__(self) -> None:
        if set(self.class_range) != set(DETECTION_CLASSES):
            raise MTAConfigError(
                f"Expected `class_range` to name the classes {sorted(DETECTION_CLASSES)}, "
                f"got {sorted(self.class_range)}"
            )
        if self.dist_th_tp not in self.dist_ths:
            raise MTAConfigError(
                f"Expected `dist_th_tp` to be one of `dist_ths` {self.dist_ths}, got {self.dist_th_tp}"
            )
        if not (0 <= self.min_precision < 1 and 0 <= self.min_recall <= 1):
            raise MTAConfigError(
                "Expected `min_precision` in [0, 1) and `min_recall` in [0, 1], got "
                f"{self.min_precision} and {self.min_recall}"
            )


@dataclass
class DetectionBoxes:
    """Flat, filtered boxes of all samples (what the metric keeps between updates).

    Attributes:
        boxes: ``[K, 9]`` float64 decoded ego-frame boxes.
        scores: ``[K]`` float64 (ground truth: unused zeros).
        labels: ``[K]`` int64 index into :data:`~mta_plugin.boxes.DETECTION_CLASSES`.
        attributes: ``[K]`` int64 index into :data:`~mta_plugin.boxes.ATTRIBUTES`, -1 none.
        sample: ``[K]`` int64 sample index.
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    attributes: np.ndarray
    sample: np.ndarray

    def select(self, mask: np.ndarray) -> DetectionBoxes:
        """The boxes where ``mask`` is true."""
        return DetectionBoxes(self.boxes[mask], self.scores[mask], self.labels[mask],
                              self.attributes[mask], self.sample[mask])


@dataclass
class ClassCurves:
    """The devkit's ``DetectionMetricData`` of one class at one distance threshold."""

    recall: np.ndarray
    precision: np.ndarray
    confidence: np.ndarray
    errors: dict[str, np.ndarray]

    @classmethod
    def no_predictions(cls) -> ClassCurves:
        """The devkit's curve for a class without ground truth or without any match."""
        return cls(np.linspace(0, 1, _NELEM), np.zeros(_NELEM), np.zeros(_NELEM),
                   {m: np.ones(_NELEM) for m in TP_METRICS})

    @property
    def max_recall_ind(self) -> int:
        """Index of the last non-zero confidence (0 if none), as the devkit."""
        nonzero = np.nonzero(self.confidence)[0]
        return int(nonzero[-1]) if len(nonzero) else 0


@dataclass
class DetectionEvaluation:
    """Everything one evaluation produced: the flat metrics and the curves behind them."""

    metrics: dict[str, float]
    curves: dict[tuple[str, float], ClassCurves]
    config: DetectionConfig


def ego_distance(xy: np.ndarray) -> np.ndarray:
    """BEV distance to the ego origin, with the devkit's ``np.sqrt(np.sum(xy ** 2))`` rounding."""
    return np.sqrt(xy[:, 0] ** 2 + xy[:, 1] ** 2)


def _norm2(diff: np.ndarray) -> np.ndarray:
    """Row norms with ``np.linalg.norm``'s rounding on a single vector (a dot product)."""
    if hasattr(np, "vecdot"):
        return np.sqrt(np.vecdot(diff, diff))
    return np.sqrt((diff[:, None, :] @ diff[:, :, None])[:, 0, 0])


def _processing_order(scores: np.ndarray) -> np.ndarray:
    """Indices in the devkit's order: descending score, ties by descending index."""
    return np.lexsort((np.arange(len(scores)), scores))[::-1]


def _candidate_pairs(pred: DetectionBoxes, gt: DetectionBoxes, max_dist: float, chunk: int = 1 << 21):
    """(pred, gt, distance) for same sample and class with distance < max_dist."""
    num_classes = len(DETECTION_CLASSES)
    gt_group = gt.sample * num_classes + gt.labels
    gt_sorted = np.argsort(gt_group, kind="stable")
    gt_keys = gt_group[gt_sorted]
    pred_group = pred.sample * num_classes + pred.labels
    lo = np.searchsorted(gt_keys, pred_group, side="left")
    sizes = np.searchsorted(gt_keys, pred_group, side="right") - lo
    out_p, out_g, out_d = [], [], []
    bounds = np.concatenate([[0], np.cumsum(sizes)])
    start = 0
    while start < len(pred.scores):
        stop = int(np.searchsorted(bounds, bounds[start] + chunk, side="right")) - 1
        stop = max(stop, start + 1)
        idx = np.arange(start, min(stop, len(pred.scores)))
        sz = sizes[idx]
        p = np.repeat(idx, sz)
        offset = np.arange(int(sz.sum())) - np.repeat(np.cumsum(sz) - sz, sz)
        g = gt_sorted[np.repeat(lo[idx], sz) + offset]
        d = _norm2(pred.boxes[p, :2] - gt.boxes[g, :2])
        keep = d < max_dist
        out_p.append(p[keep])
        out_g.append(g[keep])
        out_d.append(d[keep])
        start = int(idx[-1]) + 1
    if not out_p:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(out_p), np.concatenate(out_g), np.concatenate(out_d)


def greedy_match(pred: DetectionBoxes, gt: DetectionBoxes, dist_ths: Sequence[float]) -> np.ndarray:
    """The devkit's greedy centre-distance matching, for every threshold at once.

    Args:
        pred: predictions (any samples, classes).
        gt: ground truth.
        dist_ths: thresholds (m).

    Returns:
        ``[len(dist_ths), P]`` int64: the matched ground-truth index of each prediction, -1 if
        it is a false positive.
    """
    matched = np.full((len(dist_ths), len(pred.scores)), -1, dtype=np.int64)
    if len(pred.scores) == 0 or len(gt.scores) == 0:
        return matched
    rank_of = np.empty(len(pred.scores), dtype=np.int64)
    rank_of[_processing_order(pred.scores)] = np.arange(len(pred.scores))
    group = pred.sample * len(DETECTION_CLASSES) + pred.labels
    pairs_p, pairs_g, pairs_d = _candidate_pairs(pred, gt, max(dist_ths))
    for t, th in enumerate(dist_ths):
        keep = pairs_d < th
        p, g, d = pairs_p[keep], pairs_g[keep], pairs_d[keep]
        active = sorted_unique(p)
        if len(active) == 0:
            continue
        # rank of each active prediction among the active ones of its group
        by_group = active[np.lexsort((rank_of[active], group[active]))]
        first = np.ones(len(by_group), dtype=bool)
        first[1:] = group[by_group][1:] != group[by_group][:-1]
        starts = np.maximum.accumulate(np.where(first, np.arange(len(by_group)), 0))
        round_of = np.empty(len(pred.scores), dtype=np.int64)
        round_of[by_group] = np.arange(len(by_group)) - starts
        order = np.lexsort((g, d, p, round_of[p]))
        p, g, r = p[order], g[order], round_of[p[order]]
        bounds = np.searchsorted(r, np.arange(int(r.max()) + 2))
        taken = np.zeros(len(gt.scores), dtype=bool)
        for k in range(len(bounds) - 1):
            seg_p, seg_g = p[bounds[k]:bounds[k + 1]], g[bounds[k]:bounds[k + 1]]
            free = ~taken[seg_g]
            seg_p, seg_g = seg_p[free], seg_g[free]
            if len(seg_p) == 0:
                continue
            first_idx = run_starts(seg_p)  # segment sorted by prediction, then distance
            winners = seg_p[first_idx]
            matched[t, winners] = seg_g[first_idx]
            taken[seg_g[first_idx]] = True
    return matched


def _cummean(x: np.ndarray) -> np.ndarray:
    """The devkit's NaN-aware cumulative mean."""
    if np.isnan(x).sum() == len(x):
        return np.ones(len(x))
    sum_vals = np.nancumsum(x.astype(float))
    count_vals = np.cumsum(~np.isnan(x))
    return np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals), where=count_vals != 0)


def _angle_diff(x: np.ndarray, y: np.ndarray, period: float) -> np.ndarray:
    diff = (x - y + period / 2) % period - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def _match_errors(pred: DetectionBoxes, gt: DetectionBoxes, p: np.ndarray, g: np.ndarray,
                  class_name: str) -> dict[str, np.ndarray]:
    pb, gb = pred.boxes[p], gt.boxes[g]
    gs, ps = gb[:, 3:6], pb[:, 3:6]
    inter = np.minimum(gs, ps)
    inter_vol = inter[:, 0] * inter[:, 1] * inter[:, 2]
    union = gs[:, 0] * gs[:, 1] * gs[:, 2] + ps[:, 0] * ps[:, 1] * ps[:, 2] - inter_vol
    period = np.pi if class_name == "barrier" else 2 * np.pi
    gt_attr, pred_attr = gt.attributes[g], pred.attributes[p]
    return {
        "trans_err": _norm2(pb[:, :2] - gb[:, :2]),
        "vel_err": _norm2(pb[:, 7:9] - gb[:, 7:9]),
        "scale_err": 1 - inter_vol / union,
        "orient_err": np.abs(_angle_diff(_wrap(gb[:, 6]), _wrap(pb[:, 6]), period)),
        "attr_err": 1 - np.where(gt_attr < 0, np.nan, (gt_attr == pred_attr).astype(float)),
    }


def _wrap(yaw: np.ndarray) -> np.ndarray:
    """Yaw in (-pi, pi], as the devkit reads it back from a quaternion."""
    return np.arctan2(np.sin(yaw), np.cos(yaw))


def accumulate(pred: DetectionBoxes, gt: DetectionBoxes, matched: np.ndarray, class_id: int,
               with_errors: bool) -> ClassCurves:
    """The devkit's ``accumulate`` for one class and one threshold, from a matching.

    Args:
        pred: predictions.
        gt: ground truth.
        matched: ``[P]`` matched ground-truth index per prediction (-1: false positive).
        class_id: the class.
        with_errors: also interpolate the TP errors (only the TP threshold needs them).

    Returns:
        The class's curves.
    """
    class_name = DETECTION_CLASSES[class_id]
    npos = int((gt.labels == class_id).sum())
    if npos == 0:
        return ClassCurves.no_predictions()
    idx = np.nonzero(pred.labels == class_id)[0]
    idx = idx[_processing_order(pred.scores[idx])]
    hit = matched[idx] >= 0
    if not hit.any():
        return ClassCurves.no_predictions()
    tp = np.cumsum(hit).astype(float)
    fp = np.cumsum(~hit).astype(float)
    conf = pred.scores[idx]
    rec_interp = np.linspace(0, 1, _NELEM)
    prec = np.interp(rec_interp, tp / float(npos), tp / (fp + tp), right=0)
    conf_interp = np.interp(rec_interp, tp / float(npos), conf, right=0)
    errors = {m: np.ones(_NELEM) for m in TP_METRICS}
    if with_errors:
        p = idx[hit]
        raw = _match_errors(pred, gt, p, matched[p], class_name)
        match_conf = pred.scores[p]
        for name in TP_METRICS:
            tmp = _cummean(raw[name])
            errors[name] = np.interp(conf_interp[::-1], match_conf[::-1], tmp[::-1])[::-1]
    return ClassCurves(rec_interp, prec, conf_interp, errors)


def calc_ap(curves: ClassCurves, min_recall: float, min_precision: float) -> float:
    """The devkit's ``calc_ap``."""
    prec = np.copy(curves.precision)[round(100 * min_recall) + 1:]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def calc_tp(curves: ClassCurves, min_recall: float, metric_name: str) -> float:
    """The devkit's ``calc_tp``."""
    first_ind = round(100 * min_recall) + 1
    last_ind = curves.max_recall_ind
    if last_ind < first_ind:
        return 1.0
    return float(np.mean(curves.errors[metric_name][first_ind:last_ind + 1]))


def _excluded(class_name: str, metric_name: str) -> bool:
    if class_name == "traffic_cone":
        return metric_name in ("attr_err", "vel_err", "orient_err")
    return class_name == "barrier" and metric_name in ("attr_err", "vel_err")


def _summary(label_aps: dict[str, list[float]], label_tp: dict[str, dict[str, float]],
             cfg: DetectionConfig, classes: Sequence[str]) -> tuple[float, dict[str, float], float]:
    """(mAP, mean TP errors, NDS) over ``classes``, as ``DetectionMetrics``."""
    mean_ap = float(np.mean([np.mean(label_aps[c]) for c in classes]))
    errors = {}
    for m in TP_METRICS:
        values = [label_tp[c][m] for c in classes]
        errors[m] = float(np.nanmean(values)) if not all(math.isnan(v) for v in values) else math.nan
    scores = [max(0.0, 1.0 - errors[m]) for m in TP_METRICS if not math.isnan(errors[m])]
    nds = float(cfg.mean_ap_weight * mean_ap + np.sum(scores)) / float(cfg.mean_ap_weight + len(TP_METRICS))
    return mean_ap, errors, nds


def evaluate_subset(pred: DetectionBoxes, gt: DetectionBoxes, matched: np.ndarray,
                    cfg: DetectionConfig) -> tuple[dict[str, list[float]], dict[str, dict[str, float]],
                                                   dict[tuple[str, float], ClassCurves]]:
    """Per-class APs, TP errors and curves of already-matched boxes."""
    class_order = list(cfg.class_range)
    label_aps: dict[str, list[float]] = {}
    label_tp: dict[str, dict[str, float]] = {}
    curves: dict[tuple[str, float], ClassCurves] = {}
    for class_name in class_order:
        class_id = DETECTION_CLASSES.index(class_name)
        label_aps[class_name] = []
        for t, th in enumerate(cfg.dist_ths):
            c = accumulate(pred, gt, matched[t], class_id, th == cfg.dist_th_tp)
            curves[(class_name, th)] = c
            label_aps[class_name].append(calc_ap(c, cfg.min_recall, cfg.min_precision))
        tp_curves = curves[(class_name, cfg.dist_th_tp)]
        label_tp[class_name] = {
            m: math.nan if _excluded(class_name, m) else calc_tp(tp_curves, cfg.min_recall, m)
            for m in TP_METRICS
        }
    return label_aps, label_tp, curves


def class_groups(frequencies: Mapping[str, float], rare: float = 0.02,
                 frequent: float = 0.20) -> dict[str, list[str]]:
    """Split classes into rare (< ``rare``), common, and frequent (> ``frequent``) groups.

    Args:
        frequencies: training-set frequency (or count) per detection class; normalised here.
        rare: upper frequency bound of the rare group.
        frequent: lower frequency bound of the frequent group.

    Returns:
        ``{"rare": [...], "common": [...], "frequent": [...]}`` (empty groups omitted).

    Raises:
        MTAConfigError: if a class is unknown or a frequency is negative or all are zero.

    Example:
        >>> class_groups({"car": 50, "pedestrian": 30, "bus": 15, "bicycle": 1})
        {'rare': ['bicycle'], 'common': ['bus'], 'frequent': ['car', 'pedestrian']}
    """
    unknown = sorted(set(frequencies) - set(DETECTION_CLASSES))
    values = [float(v) for v in frequencies.values()]
    if unknown or any(v < 0 for v in values) or sum(values) <= 0:
        raise MTAConfigError(
            "Expected `class_frequencies` to map detection classes to non-negative numbers with a "
            f"positive sum, got {dict(frequencies)!r}"
        )
    total = sum(values)
    groups: dict[str, list[str]] = {"rare": [], "common": [], "frequent": []}
    for name in DETECTION_CLASSES:
        if name not in frequencies:
            continue
        f = float(frequencies[name]) / total
        groups["rare" if f < rare else "frequent" if f > frequent else "common"].append(name)
    return {k: v for k, v in groups.items() if v}


def scene_conditions(description: str) -> dict[str, str]:
    """Weather and time of day from a nuScenes scene description.

    nuScenes writes them in the free-text ``scene.description`` ("Night, rain, ...").

    Example:
        >>> scene_conditions("Night, big street, rain, peds")
        {'weather': 'rainy', 'time_of_day': 'night'}
    """
    text = description.lower()
    return {"weather": "rainy" if re.search(r"\brain", text) else "sunny",
            "time_of_day": "night" if re.search(r"\bnight", text) else "day"}


def _flat_metrics(label_aps, label_tp, cfg: DetectionConfig) -> dict[str, float]:
    classes = list(cfg.class_range)
    mean_ap, errors, nds = _summary(label_aps, label_tp, cfg, classes)
    out = {"mAP": mean_ap, "NDS": nds}
    out.update({f"m{TP_METRIC_KEYS[m]}": errors[m] for m in TP_METRICS})
    for c in classes:
        out[f"AP/{c}"] = float(np.mean(label_aps[c]))
        for th, ap in zip(cfg.dist_ths, label_aps[c]):
            out[f"AP/{c}@{th:g}"] = ap
        for m in TP_METRICS:
            out[f"{TP_METRIC_KEYS[m]}/{c}"] = label_tp[c][m]
    return out


def evaluate_detection(
    pred: DetectionBoxes,
    gt: DetectionBoxes,
    cfg: DetectionConfig | None = None,
    class_frequencies: Mapping[str, float] | None = None,
    weather: np.ndarray | None = None,
    time_of_day: np.ndarray | None = None,
) -> DetectionEvaluation:
    """Evaluate filtered flat boxes; the core of :func:`nuscenes_detection` and the metric.

    Args:
        pred: filtered predictions.
        gt: filtered ground truth.
        cfg: settings (default ``detection_cvpr_2019``).
        class_frequencies: training-set class frequencies for the rare/common/frequent mAP.
        weather: ``[S]`` per sample: index into :data:`WEATHERS`, -1 unknown.
        time_of_day: ``[S]`` per sample: index into :data:`TIMES_OF_DAY`, -1 unknown.

    Returns:
        The flat metrics and the curves.
    """
    cfg = cfg or DetectionConfig()
    matched = greedy_match(pred, gt, cfg.dist_ths)
    label_aps, label_tp, curves = evaluate_subset(pred, gt, matched, cfg)
    metrics = _flat_metrics(label_aps, label_tp, cfg)
    if class_frequencies is not None:
        for name, classes in class_groups(class_frequencies).items():
            metrics[f"mAP/{name}"] = float(np.mean([np.mean(label_aps[c]) for c in classes]))
    for values, names in ((weather, WEATHERS), (time_of_day, TIMES_OF_DAY)):
        if values is None or not (values >= 0).any():
            continue
        for code, name in enumerate(names):
            chosen = np.nonzero(values == code)[0]
            if len(chosen) == 0:
                continue
            pmask, gmask = np.isin(pred.sample, chosen), np.isin(gt.sample, chosen)
            # greedy matching never crosses samples: the subset keeps the full-set matches
            remap = np.full(len(gt.scores), -1, dtype=np.int64)
            remap[np.nonzero(gmask)[0]] = np.arange(int(gmask.sum()))
            sub_matched = np.where(matched[:, pmask] >= 0, remap[matched[:, pmask]], -1)
            aps, tps, _ = evaluate_subset(pred.select(pmask), gt.select(gmask), sub_matched, cfg)
            mean_ap, _, nds = _summary(aps, tps, cfg, list(cfg.class_range))
            metrics[f"mAP/{name}"] = mean_ap
            metrics[f"NDS/{name}"] = nds
    return DetectionEvaluation(metrics, curves, cfg)


# --------------------------------------------------------------------------- input handling


def _as_array(value, name: str, dtype, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise DataFormatError(f"Expected `{name}` to be numeric, got {type(value).__name__}") from exc
    if arr.ndim != 1 + len(shape_tail) or tuple(arr.shape[1:]) != shape_tail:
        raise DataFormatError(
            f"Expected `{name}` to have shape [N{''.join(f', {s}' for s in shape_tail)}], got {tuple(arr.shape)}"
        )
    return arr


def _check_indices(arr: np.ndarray, name: str, high: int, allow_none: bool) -> None:
    low = -1 if allow_none else 0
    if len(arr) and (arr.min() < low or arr.max() >= high):
        raise DataFormatError(f"Expected `{name}` in [{low}, {high - 1}], got values in [{arr.min()}, {arr.max()}]")


def _sample_boxes(record: Mapping, name: str, is_pred: bool) -> dict[str, np.ndarray]:
    if not isinstance(record, Mapping) or "boxes" not in record or "labels" not in record:
        raise DataFormatError(f"Expected `{name}` to be a dict with 'boxes' and 'labels', got {record!r:.80}")
    boxes = _as_array(record["boxes"], f"{name}['boxes']", np.float64, (9,))
    n = len(boxes)
    labels = _as_array(record["labels"], f"{name}['labels']", np.int64)
    _check_indices(labels, f"{name}['labels']", len(DETECTION_CLASSES), False)
    attrs = (_as_array(record["attributes"], f"{name}['attributes']", np.int64)
             if record.get("attributes") is not None else np.full(n, -1, dtype=np.int64))
    _check_indices(attrs, f"{name}['attributes']", len(ATTRIBUTES), True)
    if is_pred:
        if "scores" not in record:
            raise DataFormatError(f"Expected `{name}` to have 'scores', got keys {sorted(record)}")
        scores = _as_array(record["scores"], f"{name}['scores']", np.float64)
    else:
        scores = np.zeros(n)
    num_pts = (_as_array(record["num_pts"], f"{name}['num_pts']", np.int64)
               if not is_pred and record.get("num_pts") is not None else np.full(n, -1, dtype=np.int64))
    for key, arr in (("labels", labels), ("attributes", attrs), ("scores", scores), ("num_pts", num_pts)):
        if len(arr) != n:
            raise DataFormatError(f"Expected `{name}['{key}']` to have {n} entries like 'boxes', got {len(arr)}")
    if not np.isfinite(boxes[:, :7]).all() or np.isnan(scores).any():
        raise DataFormatError(f"Expected `{name}` boxes (x..yaw) and scores to be finite, got NaN or inf")
    if n and (boxes[:, 3:6] <= 0).any():
        raise DataFormatError(f"Expected `{name}['boxes']` sizes w, l, h > 0, got {boxes[:, 3:6].min()}")
    return {"boxes": boxes, "labels": labels, "attributes": attrs, "scores": scores, "num_pts": num_pts}


def _meta_codes(record: Mapping, name: str) -> tuple[int, int]:
    meta = record.get("meta") or {}
    codes = []
    for key, allowed in (("weather", WEATHERS), ("time_of_day", TIMES_OF_DAY)):
        value = meta.get(key)
        if value is None:
            codes.append(-1)
        elif value in allowed:
            codes.append(allowed.index(value))
        else:
            raise DataFormatError(f"Expected `{name}['meta']['{key}']` to be one of {allowed}, got {value!r}")
    return codes[0], codes[1]


def flatten_detection_inputs(preds: Sequence[Mapping], targets: Sequence[Mapping],
                             cfg: DetectionConfig | None = None, sample_offset: int = 0):
    """Check, range-filter and flatten one batch of per-sample dicts.

    Args:
        preds: per sample ``{"boxes" [N, 9], "scores" [N], "labels" [N], "attributes"?}``.
        targets: per sample ``{"boxes" [M, 9], "labels" [M], "attributes"?, "num_pts"?, "meta"?}``.
        cfg: settings (class ranges, box limit).
        sample_offset: index given to the first sample.

    Returns:
        ``(pred_boxes, gt_boxes, weather [S], time_of_day [S])``.

    Raises:
        DataFormatError: naming the sample and field at fault.
    """
    cfg = cfg or DetectionConfig()
    if len(preds) != len(targets):
        raise DataFormatError(f"Expected as many `preds` as `targets`, got {len(preds)} and {len(targets)}")
    ranges = np.array([cfg.class_range[c] for c in DETECTION_CLASSES])
    parts: dict[str, list[dict[str, np.ndarray]]] = {"pred": [], "gt": []}
    weather, tod = [], []
    for i, (pred, target) in enumerate(zip(preds, targets)):
        p = _sample_boxes(pred, f"preds[{i}]", True)
        if len(p["scores"]) > cfg.max_boxes_per_sample:
            raise DataFormatError(
                f"Expected at most {cfg.max_boxes_per_sample} boxes in `preds[{i}]` (nuScenes limit), got "
                f"{len(p['scores'])}; keep the top-scoring ones"
            )
        g = _sample_boxes(target, f"targets[{i}]", False)
        w, t = _meta_codes(target, f"targets[{i}]")
        weather.append(w)
        tod.append(t)
        for kind, rec in (("pred", p), ("gt", g)):
            keep = ego_distance(rec["boxes"][:, :2]) < ranges[rec["labels"]]
            keep &= rec["num_pts"] != 0
            rec = {k: v[keep] for k, v in rec.items()}
            rec["sample"] = np.full(int(keep.sum()), sample_offset + i, dtype=np.int64)
            parts[kind].append(rec)

    def merge(items: list[dict[str, np.ndarray]]) -> DetectionBoxes:
        if not items:
            return DetectionBoxes(np.zeros((0, 9)), np.zeros(0), np.zeros(0, np.int64),
                                  np.zeros(0, np.int64), np.zeros(0, np.int64))
        cat = {k: np.concatenate([it[k] for it in items]) for k in items[0]}
        return DetectionBoxes(cat["boxes"], cat["scores"], cat["labels"], cat["attributes"], cat["sample"])

    return merge(parts["pred"]), merge(parts["gt"]), np.array(weather, np.int64), np.array(tod, np.int64)


def nuscenes_detection(
    preds: Sequence[Mapping],
    targets: Sequence[Mapping],
    config: DetectionConfig | None = None,
    class_frequencies: Mapping[str, float] | None = None,
) -> dict[str, torch.Tensor]:
    """nuScenes detection metrics (mAP, NDS, TP errors, per class, breakdowns) of a whole set.

    Args:
        preds: per sample ``{"boxes" [N, 9] decoded ego-frame, "scores" [N], "labels" [N],
            "attributes" [N] (optional, -1 none)}``.
        targets: per sample ``{"boxes" [M, 9], "labels" [M], "attributes"?, "num_pts"? (0: dropped),
            "meta"? {"weather": "sunny"|"rainy", "time_of_day": "day"|"night"}}``.
        config: settings (default ``detection_cvpr_2019``).
        class_frequencies: training-set frequency per class, for ``mAP/rare|common|frequent``.

    Returns:
        A flat dict of 0-d float64 tensors, the values the ``NuScenesDetection`` class computes (TP errors of
        classes the devkit excludes are NaN).

    Example:
        >>> box = torch.tensor([[10.0, 0, 0, 2, 4, 1.5, 0, 0, 0]])
        >>> out = nuscenes_detection([{"boxes": box, "scores": torch.tensor([0.9]), "labels": torch.tensor([0])}],
        ...                          [{"boxes": box, "labels": torch.tensor([0])}])
        >>> round(float(out["AP/car"]), 3), round(float(out["ATE/car"]), 3), round(float(out["mATE"]), 3)
        (1.0, 0.0, 0.9)
    """
    cfg = config or DetectionConfig()
    pred, gt, weather, tod = flatten_detection_inputs(preds, targets, cfg)
    return scalar_tensors(evaluate_detection(pred, gt, cfg, class_frequencies, weather, tod).metrics)
