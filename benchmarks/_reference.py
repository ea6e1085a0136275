"""Run the reference implementations on this package's inputs (for tests and benchmarks; not in the wheel).

The benchmarks import it as ``_reference`` (``python benchmarks/bench_metrics.py`` puts this folder on
``sys.path``); the tests as ``benchmarks._reference`` (``tests`` and ``benchmarks`` are packages).
Nothing here is used by the metrics themselves: it converts the metric inputs into the
objects nuscenes-devkit 1.2.0 and pycocoevalcap expect and calls their own code, so
that values can be compared on exactly the same boxes and tokens.

nuscenes-devkit 1.2.0 declares ``numpy<2`` but its detection evaluation runs on numpy 2;
install it without dependencies plus the modules its package ``__init__`` imports::

    pip install --no-deps nuscenes-devkit==1.2.0 pyquaternion
    pip install opencv-python-headless cachetools scikit-learn tqdm shapely matplotlib
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from mta_plugin.boxes import ATTRIBUTES, DETECTION_CLASSES
from mta_plugin.metrics.functional.nuscenes_detection import TP_METRIC_KEYS, DetectionConfig

_DEVKIT_HINT = (
    "`pip install --no-deps nuscenes-devkit==1.2.0 pyquaternion && "
    "pip install opencv-python-headless cachetools`"
)


class _NoBikeRacks:
    """Stands in for the NuScenes table lookups of ``filter_eval_boxes``: no bike racks."""

    def get(self, table: str, token: str) -> dict:
        return {"anns": []}


def _devkit_boxes(records: Sequence[Mapping], is_pred: bool):
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.data_classes import DetectionBox
    from pyquaternion import Quaternion

    boxes = EvalBoxes()
    for i, record in enumerate(records):
        arr = np.asarray(record["boxes"], dtype=np.float64).reshape(-1, 9)
        labels = np.asarray(record["labels"]).reshape(-1)
        attrs = record.get("attributes")
        attrs = np.full(len(arr), -1) if attrs is None else np.asarray(attrs).reshape(-1)
        scores = np.asarray(record["scores"], dtype=np.float64) if is_pred else None
        num_pts = record.get("num_pts") if not is_pred else None
        items = []
        for k, b in enumerate(arr):
            q = Quaternion(axis=[0.0, 0.0, 1.0], radians=float(b[6]))
            items.append(DetectionBox(
                sample_token=f"s{i}",
                translation=(float(b[0]), float(b[1]), float(b[2])),
                size=(float(b[3]), float(b[4]), float(b[5])),
                rotation=tuple(float(v) for v in q.elements),
                velocity=(float(b[7]), float(b[8])),
                ego_translation=(float(b[0]), float(b[1]), float(b[2])),
                num_pts=int(num_pts[k]) if num_pts is not None else -1,
                detection_name=DETECTION_CLASSES[int(labels[k])],
                detection_score=float(scores[k]) if is_pred else -1.0,
                attribute_name=ATTRIBUTES[int(attrs[k])] if attrs[k] >= 0 else "",
            ))
        boxes.add_boxes(f"s{i}", items)
    return boxes


def devkit_detection(preds: Sequence[Mapping], targets: Sequence[Mapping],
                     config: DetectionConfig | None = None) -> dict[str, float]:
    """nuscenes-devkit 1.2.0's ``DetectionEval.evaluate`` on in-memory ego-frame boxes.

    Args:
        preds: as for :func:`~mta_plugin.metrics.functional.nuscenes_detection`.
        targets: as for :func:`~mta_plugin.metrics.functional.nuscenes_detection`.
        config: settings of this package to evaluate with instead; default: the devkit's own
            ``config_factory("detection_cvpr_2019")``, so that the reference never takes its settings from
            the package it checks.

    Returns:
        The devkit's numbers under this package's key names.

    Raises:
        ModuleNotFoundError: if nuscenes-devkit is not installed (the message says how).
    """
    try:
        from nuscenes.eval.common.loaders import filter_eval_boxes
        from nuscenes.eval.detection.config import config_factory
        from nuscenes.eval.detection.data_classes import DetectionConfig as DevkitConfig
        from nuscenes.eval.detection.evaluate import DetectionEval
    except ImportError as exc:
        raise ModuleNotFoundError(f"nuscenes-devkit is needed for the reference: {_DEVKIT_HINT}") from exc
    if config is None:
        devkit_cfg = config_factory("detection_cvpr_2019")
    else:
        devkit_cfg = DevkitConfig(dict(config.class_range), "center_distance", list(config.dist_ths),
                                  config.dist_th_tp, config.min_recall, config.min_precision,
                                  config.max_boxes_per_sample, config.mean_ap_weight)
    evaluator = DetectionEval.__new__(DetectionEval)  # skips the file loading of __init__
    evaluator.cfg, evaluator.verbose = devkit_cfg, False

    def filtered(boxes):
        # the devkit's filter cannot tell the box type of a set without any box (and need not filter it)
        return filter_eval_boxes(_NoBikeRacks(), boxes, devkit_cfg.class_range) if boxes.all else boxes

    evaluator.pred_boxes = filtered(_devkit_boxes(preds, True))
    evaluator.gt_boxes = filtered(_devkit_boxes(targets, False))
    metrics, _ = evaluator.evaluate()
    out = {"mAP": metrics.mean_ap, "NDS": metrics.nd_score}
    out.update({f"m{TP_METRIC_KEYS[m]}": v for m, v in metrics.tp_errors.items()})
    for c in devkit_cfg.class_range:
        out[f"AP/{c}"] = float(metrics.mean_dist_aps[c])
        for th in devkit_cfg.dist_ths:
            out[f"AP/{c}@{th:g}"] = metrics.get_label_ap(c, th)
        for m, key in TP_METRIC_KEYS.items():
            out[f"{key}/{c}"] = metrics.get_label_tp(c, m)
    return out


def coco_caption_scores(hyps: Sequence[str], refs: Sequence[Sequence[str]],
                        scorers: Sequence[str] = ("bleu", "cider", "rouge")) -> dict[str, object]:
    """pycocoevalcap's scorers on already tokenized captions.

    Args:
        hyps: one tokenized hypothesis per sample.
        refs: the tokenized references of each sample.
        scorers: any of ``"bleu"``, ``"cider"``, ``"rouge"``, ``"meteor"``.

    Returns:
        ``{name: (corpus score, per-sample scores)}`` with pycocoevalcap's own return values.
    """
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge

    gts = {i: list(r) for i, r in enumerate(refs)}
    res = {i: [h] for i, h in enumerate(hyps)}
    out: dict[str, object] = {}
    if "bleu" in scorers:
        out["bleu"] = Bleu(4).compute_score(gts, res, verbose=0)
    if "cider" in scorers:
        out["cider"] = Cider().compute_score(gts, res)
    if "rouge" in scorers:
        out["rouge"] = Rouge().compute_score(gts, res)
    if "meteor" in scorers:
        from pycocoevalcap.meteor.meteor import Meteor

        meteor = Meteor()
        out["meteor"] = meteor.compute_score(gts, res)
        del meteor
    return out
