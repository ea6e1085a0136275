"""``DenseCaptioning``: m@IoU=k dense-captioning metric (paper or TOD3Cap-compatible), DDP-safe."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from itertools import chain, islice
from typing import Any, ClassVar

import torch

from mta_plugin.metrics._sync import TypedListStateMetric
from mta_plugin.metrics._text_state import decode_texts, encode_texts
from mta_plugin.metrics.functional._parallel import paused_gc, resolve_workers
from mta_plugin.metrics.functional.dense_captioning import (
    SCORERS,
    CaptionItems,
    check_dense_options,
    match_dense_captions,
    meteor_available,
    score_dense_captions,
)
from mta_plugin.metrics.functional.meteor import shared_meteor_scorer


class DenseCaptioning(TypedListStateMetric):
    """Dense-captioning m@IoU=k (BLEU-1..4, CIDEr-D, ROUGE-L, METEOR) as a torchmetrics ``Metric``.

    ``update`` matches boxes per sample and keeps, per item, the match IoU and the
    tokenized captions (as uint8 tensors, so the standard torchmetrics gather syncs
    them). ``compute`` gathers every rank's items *before* scoring, so CIDEr-D's document
    frequencies and the corpus statistics are those of the whole evaluated set. See
    :mod:`mta_plugin.metrics.functional.dense_captioning` for the two modes side by side.

    Args:
        iou_thresholds: the ``k`` of m@IoU=k.
        scorers: any of ``"bleu"``, ``"cider"``, ``"rouge"``, ``"meteor"``.
        mode: ``"paper"`` (rotated IoU, one-to-one, mean over GT) or ``"tod3cap_compat"``.
        on_missing_meteor: without Java, ``"warn"`` (METEOR keys left out) or ``"raise"``.
        workers: threads for ``compute``'s scorers: ``1``, ``2`` (the n-gram and ROUGE-L passes on two
            threads) or ``None`` (2 on a large set when a core is idle). Same values.
        kwargs: passed to :class:`torchmetrics.Metric` (``sync_on_compute``, ``process_group``...).

    Raises:
        MTAConfigError: for an unknown mode, scorer or a threshold outside [0, 1].

    Example:
        >>> box = torch.tensor([[5.0, 0, 0, 2, 4, 1.5, 0, 0, 0]])
        >>> metric = DenseCaptioning(scorers=("bleu", "rouge"))
        >>> metric.update([{"boxes": box, "captions": ["a red car"]}],
        ...               [{"boxes": box, "captions": [["a red car", "a car"]]}])
        >>> metric.compute()["ROUGE-L@0.5"]
        tensor(1., dtype=torch.float64)
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False
    STATE_SPECS: ClassVar[dict[str, tuple[torch.dtype, tuple[int, ...]]]] = {
        "item_iou": (torch.float64, ()),
        "candidate_text": (torch.uint8, ()),
        "reference_text": (torch.uint8, ()),
        "reference_count": (torch.int64, ()),
    }

    def __init__(self, iou_thresholds: Sequence[float] = (0.25, 0.5), scorers: Sequence[str] = SCORERS,
                 mode: str = "paper", on_missing_meteor: str = "warn", workers: int | None = None,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        check_dense_options(iou_thresholds, scorers, mode)
        self.iou_thresholds = tuple(float(k) for k in iou_thresholds)
        self.scorers = tuple(scorers)
        self.mode = mode
        resolve_workers(workers, 0)  # validate now, not at the end of the epoch
        self.workers = workers
        self.use_meteor = "meteor" in self.scorers and meteor_available(on_missing_meteor)
        self._add_list_states()

    def update(self, preds: Sequence[Mapping], targets: Sequence[Mapping]) -> None:
        """Match one batch of samples and keep its caption items.

        Args:
            preds: per sample ``{"boxes": [N, 9], "captions": list[str] (N), "scores"?: [N]}``;
                ``scores`` are accepted and not used: m@IoU considers every predicted box (keep
                only the boxes you want scored, as TOD3Cap keeps its detector's output).
            targets: per sample ``{"boxes": [M, 9], "captions": list[str] | list[list[str]] (M)}``.
        """
        items = match_dense_captions(preds, targets, self.mode)
        self.item_iou.append(torch.from_numpy(items.iou).to(self.device))
        self.candidate_text.append(encode_texts(items.candidates).to(self.device))
        self.reference_text.append(encode_texts(list(chain.from_iterable(items.references))).to(self.device))
        self.reference_count.append(torch.tensor([len(r) for r in items.references], dtype=torch.int64,
                                                 device=self.device))

    def items(self) -> CaptionItems:
        """The (synced, when called inside ``compute``) caption items."""
        iou = self._state_tensor("item_iou").numpy()
        counts = self._state_tensor("reference_count")
        with paused_gc():  # hundreds of thousands of short lists: no cycles, but each burst would scan them all
            candidates = decode_texts(self._state_tensor("candidate_text"))
            flat = decode_texts(self._state_tensor("reference_text"))
            if bool((counts == 1).all()):  # one reference per item, as in TOD3Cap
                references = [[r] for r in flat]
            else:
                rest = iter(flat)
                references = [list(islice(rest, count)) for count in counts.tolist()]
        return CaptionItems(iou, candidates, references)

    def compute(self) -> dict[str, torch.Tensor]:
        """m@IoU=k for every threshold and scorer, e.g. ``{"CIDEr@0.5": ..., "BLEU-4@0.25": ...}``.

        Returns:
            0-d float64 tensors (torchmetrics' convention, so ``MetricCollection`` and
            ``LightningModule.log_dict`` take them), as the functional
            :func:`~mta_plugin.metrics.functional.dense_captioning` returns them.
        """
        meteor = shared_meteor_scorer() if self.use_meteor else None
        values = score_dense_captions(self.items(), self.iou_thresholds, self.scorers, self.mode, meteor,
                                      self.workers)
        return self._as_tensors(values)

    def plot(self, val: Mapping[str, float | torch.Tensor] | None = None, ax: Any = None) -> tuple[Any, Any]:
        """Bar chart of the computed values (torchmetrics' ``plot`` convention).

        Args:
            val: a result of :meth:`compute`; default: compute now.
            ax: a matplotlib axis to draw on.

        Returns:
            ``(figure, axis)``.
        """
        from mta_plugin.metrics.plotting import plot_metric_bars

        return plot_metric_bars(val if val is not None else self.compute(), ax=ax, title="Dense captioning")
