"""``NuScenesDetection``: nuScenes mAP / NDS / TP errors and breakdowns as a torchmetrics ``Metric``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from mta_plugin.metrics._sync import TypedListStateMetric
from mta_plugin.metrics.functional.nuscenes_detection import (
    DetectionBoxes,
    DetectionConfig,
    DetectionEvaluation,
    class_groups,
    evaluate_detection,
    flatten_detection_inputs,
)


class NuScenesDetection(TypedListStateMetric):
    """nuScenes detection metrics (``detection_cvpr_2019``), equal to nuscenes-devkit 1.2.0.

    ``update`` checks and range-filters one batch and keeps the boxes as flat tensors
    (per-sample counts let ``compute`` rebuild sample ids after a DDP gather).
    ``compute`` returns a flat dict: ``mAP``, ``NDS``, ``mATE`` ... ``mAAE``,
    ``AP/<class>``, ``AP/<class>@<th>``, ``ATE/<class>`` ..., and the breakdowns
    ``mAP/rare|common|frequent`` (when ``class_frequencies`` is given) and
    ``mAP/<condition>``, ``NDS/<condition>`` for sunny / rainy / day / night samples (when
    targets carry ``meta``). The curves of the last ``compute`` stay in :attr:`evaluation`
    for :meth:`plot`, :meth:`plot_pr_curves` and :meth:`save_plots`.

    Args:
        config: evaluation settings (default ``detection_cvpr_2019``).
        class_frequencies: training-set frequency (or count) per class for the class groups
            (rare < 2 %, common 2-20 %, frequent > 20 %).
        kwargs: passed to :class:`torchmetrics.Metric`.

    Example:
        >>> box = torch.tensor([[10.0, 0, 0, 2, 4, 1.5, 0, 0, 0]])
        >>> metric = NuScenesDetection()
        >>> metric.update([{"boxes": box, "scores": torch.tensor([0.9]), "labels": torch.tensor([0])}],
        ...               [{"boxes": box, "labels": torch.tensor([0])}])
        >>> metric.compute()["AP/car"].round(decimals=3)
        tensor(1., dtype=torch.float64)
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False
    STATE_SPECS: ClassVar[dict[str, tuple[torch.dtype, tuple[int, ...]]]] = {
        "pred_boxes": (torch.float64, (9,)),
        "pred_scores": (torch.float64, ()),
        "pred_labels": (torch.int64, ()),
        "pred_attributes": (torch.int64, ()),
        "pred_per_sample": (torch.int64, ()),
        "gt_boxes": (torch.float64, (9,)),
        "gt_labels": (torch.int64, ()),
        "gt_attributes": (torch.int64, ()),
        "gt_per_sample": (torch.int64, ()),
        "sample_weather": (torch.int64, ()),
        "sample_time_of_day": (torch.int64, ()),
    }

    def __init__(self, config: DetectionConfig | None = None,
                 class_frequencies: Mapping[str, float] | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.config = config or DetectionConfig()
        if class_frequencies is not None:
            class_groups(class_frequencies)  # validate now, not at the end of the epoch
        self.class_frequencies = dict(class_frequencies) if class_frequencies is not None else None
        self.evaluation: DetectionEvaluation | None = None
        self._add_list_states()

    def update(self, preds: Sequence[Mapping], targets: Sequence[Mapping]) -> None:
        """Check, filter and keep one batch of samples.

        Args:
            preds: per sample ``{"boxes" [N, 9], "scores" [N], "labels" [N], "attributes"? [N]}``.
            targets: per sample ``{"boxes" [M, 9], "labels" [M], "attributes"?, "num_pts"?, "meta"?}``.

        Raises:
            DataFormatError: naming the sample and field at fault.
        """
        pred, gt, weather, tod = flatten_detection_inputs(preds, targets, self.config)
        n = len(preds)
        values = {
            "pred_boxes": pred.boxes, "pred_scores": pred.scores, "pred_labels": pred.labels,
            "pred_attributes": pred.attributes, "pred_per_sample": np.bincount(pred.sample, minlength=n),
            "gt_boxes": gt.boxes, "gt_labels": gt.labels, "gt_attributes": gt.attributes,
            "gt_per_sample": np.bincount(gt.sample, minlength=n),
            "sample_weather": weather, "sample_time_of_day": tod,
        }
        for name, value in values.items():
            dtype = self.STATE_SPECS[name][0]
            getattr(self, name).append(torch.as_tensor(np.ascontiguousarray(value), dtype=dtype).to(self.device))

    def _boxes(self, prefix: str) -> DetectionBoxes:
        counts = self._state_tensor(f"{prefix}_per_sample").numpy()
        boxes = self._state_tensor(f"{prefix}_boxes").numpy()
        sample = np.repeat(np.arange(len(counts)), counts)
        scores = self._state_tensor("pred_scores").numpy() if prefix == "pred" else np.zeros(len(boxes))
        return DetectionBoxes(boxes, scores, self._state_tensor(f"{prefix}_labels").numpy(),
                              self._state_tensor(f"{prefix}_attributes").numpy(), sample)

    def compute(self) -> dict[str, torch.Tensor]:
        """The flat metric dict (see the class docstring); the curves go to :attr:`evaluation`.

        Returns:
            0-d float64 tensors (torchmetrics' convention; NaN where the devkit gives NaN).
            The functional :func:`~mta_plugin.metrics.functional.nuscenes_detection` returns the same
            tensors; :attr:`evaluation` ``.metrics`` holds the same values as floats.
        """
        self.evaluation = evaluate_detection(
            self._boxes("pred"), self._boxes("gt"), self.config, self.class_frequencies,
            self._state_tensor("sample_weather").numpy(), self._state_tensor("sample_time_of_day").numpy(),
        )
        return self._as_tensors(self.evaluation.metrics)

    def _evaluation(self) -> DetectionEvaluation:
        if self.evaluation is None:
            self.compute()
        assert self.evaluation is not None
        return self.evaluation

    def plot(self, val: Mapping[str, float | torch.Tensor] | None = None, ax: Any = None) -> tuple[Any, Any]:
        """Per-class AP and TP errors as grouped bars (torchmetrics' ``plot`` convention).

        Args:
            val: a result of :meth:`compute`; default: the last one (computed if needed).
            ax: a matplotlib axis to draw on.

        Returns:
            ``(figure, axis)``.
        """
        from mta_plugin.metrics.plotting import plot_class_metrics

        return plot_class_metrics(dict(val) if val is not None else self._evaluation().metrics, ax=ax)

    def plot_pr_curves(self, dist_th: float | None = None, ax: Any = None) -> tuple[Any, Any]:
        """Precision-recall curve of every class at one matching distance (default: the TP one)."""
        from mta_plugin.metrics.plotting import plot_pr_curves

        return plot_pr_curves(self._evaluation(), dist_th=dist_th, ax=ax)

    def save_plots(self, directory: str | Path) -> list[Path]:
        """Write ``pr_curves.png`` and ``class_metrics.png`` (atomically) into ``directory``."""
        from mta_plugin.metrics.plotting import save_detection_plots

        return save_detection_plots(self._evaluation(), directory)
