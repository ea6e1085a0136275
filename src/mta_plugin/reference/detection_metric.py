"""``ReferenceDetection``: nuScenes detection metrics on the reference stack's NMS-free detections.

:meth:`~mta_plugin.reference.model.TOD3CapLite.predict` returns two box sets per sample: the
captioned (query, class) pairs (``boxes``, ``scores``, ``labels``, ``captions``; TOD3Cap: top 64)
and the detections for the detection metrics (``det_boxes``, ``det_scores``, ``det_labels``;
BEVFormer's ``NMSFreeCoder``: top 300). Dense captioning scores the first set, this metric the
second, so both metrics can be updated with the same prediction list.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from mta_plugin.errors import DataFormatError
from mta_plugin.metrics import NuScenesDetection

DETECTION_KEYS = ("boxes", "scores", "labels")


def detection_predictions(preds: Sequence[Mapping]) -> list[dict]:
    """``[{"boxes", "scores", "labels"}]`` from the ``det_*`` entries of ``predict``'s output.

    Raises:
        DataFormatError: if a sample lacks a ``det_*`` entry (naming the sample and the key).
    """
    out = []
    for i, pred in enumerate(preds):
        missing = [f"det_{k}" for k in DETECTION_KEYS if f"det_{k}" not in pred]
        if missing:
            raise DataFormatError(
                f"Expected `preds[{i}]` to hold {missing} (the detections of TOD3CapLite.predict), got keys "
                f"{sorted(pred)}. HINT: use NuScenesDetection for predictions without `det_*` entries."
            )
        out.append({k: pred[f"det_{k}"] for k in DETECTION_KEYS})
    return out


class ReferenceDetection(NuScenesDetection):
    """:class:`~mta_plugin.metrics.NuScenesDetection` over the ``det_*`` boxes of each prediction.

    Example:
        >>> import torch
        >>> box = torch.tensor([[10.0, 0, 0, 2, 4, 1.5, 0, 0, 0]])
        >>> pred = {"boxes": box[:0], "scores": torch.zeros(0), "labels": torch.zeros(0, dtype=torch.long),
        ...         "det_boxes": box, "det_scores": torch.tensor([0.9]), "det_labels": torch.tensor([0])}
        >>> metric = ReferenceDetection()
        >>> metric.update([pred], [{"boxes": box, "labels": torch.tensor([0])}])
        >>> round(float(metric.compute()["AP/car"]), 3)  # compute() returns 0-d tensors
        1.0
    """

    def update(self, preds: Sequence[Mapping], targets: Sequence[Mapping]) -> None:
        """Score the ``det_*`` boxes of ``preds`` (see :meth:`NuScenesDetection.update`)."""
        super().update(detection_predictions(preds), targets)
