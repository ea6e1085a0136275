"""``FactReadout`` and ``DetectionCaptionAgreement``: readouts of the mechanism MTA acts on, DDP-safe.

See :mod:`mta_plugin.metrics.functional.readouts` for what each value means; the classes own the states.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torchmetrics import Metric

from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.metrics._sync import TypedListStateMetric
from mta_plugin.metrics.functional._arrays import scalar_tensors
from mta_plugin.metrics.functional.coherence import parse_caption
from mta_plugin.metrics.functional.readouts import (
    class_index,
    class_variance_share,
    fact_counts,
    linear_probe_accuracy,
    scene_fold,
)

FACT_KEYS = ("accuracy", "named", "forced_accuracy", "forced_top_share", "nll", "probe_accuracy", "count",
             "forced_count")
"""The keys :class:`FactReadout` returns, each as ``<name>/<key>``."""


class FactReadout(TypedListStateMetric):
    """One fact (a closed set of words, e.g. the paint colours) read out of the GT-box captions, three ways.

    ``update(preds, targets)`` reads, per sample, ``preds[b]``'s ``gt_box_index``, ``gt_box_captions`` (generated),
    ``gt_box_fact_target`` / ``gt_box_fact_forced`` / ``gt_box_fact_nll`` (the teacher-forced readout at the fact
    word) and ``gt_box_probe`` (the probed object tokens) — what :meth:`TOD3CapLite.predict` returns with
    ``gt_box_captions`` and its ``fact_words`` / ``probe_layer`` set — and ``targets[b]["captions"]`` and
    ``targets[b]["meta"]["scene_token"]`` (the probe's folds).

    Args:
        words: the fact's words, in the order of the model's ``fact_words`` (``gt_box_fact_*`` index into them).
        name: the key prefix (``colour`` gives ``colour/accuracy``, ...).
        probe_dim: width of the probed token (the Q-Former width); 0 to skip the probe.
        ridge: the probe's ridge penalty.

    Example:
        >>> metric = FactReadout(("red", "blue"), name="colour", probe_dim=0)
        >>> metric.update([{"gt_box_index": torch.tensor([0, 1]), "gt_box_captions": ["A red car.", "A car."],
        ...                 "gt_box_fact_target": torch.tensor([0, 1]), "gt_box_fact_forced": torch.tensor([0, 0]),
        ...                 "gt_box_fact_nll": torch.tensor([0.5, 1.5], dtype=torch.float64)}],
        ...               [{"captions": ["A red car.", "A blue car."], "meta": {"scene_token": "s"}}])
        >>> values = {k: round(float(v), 3) for k, v in metric.compute().items()}
        >>> values  # doctest: +NORMALIZE_WHITESPACE
        {'colour/accuracy': 0.5, 'colour/named': 0.5, 'colour/forced_accuracy': 0.5, 'colour/forced_top_share': 1.0,
         'colour/nll': 1.0, 'colour/count': 2.0, 'colour/forced_count': 2.0}
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, words: Sequence[str], name: str = "fact", probe_dim: int = 0, ridge: float = 1.0,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if not words or not all(isinstance(w, str) and w for w in words):
            raise MTAConfigError(f"Expected `words` to be a non-empty sequence of words, got {words!r}")
        if isinstance(probe_dim, bool) or not isinstance(probe_dim, int) or probe_dim < 0:
            raise MTAConfigError(f"Expected `probe_dim` to be an int >= 0, got {probe_dim!r}")
        self.words, self.name, self.probe_dim, self.ridge = tuple(words), name, probe_dim, float(ridge)
        self.STATE_SPECS = {"probe_features": (torch.float32, (probe_dim,)), "probe_labels": (torch.int64, ()),
                            "probe_folds": (torch.int64, ())}
        self._add_list_states()
        for state in ("total", "correct", "named", "forced_total", "forced_correct"):
            self.add_state(state, default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")
        self.add_state("nll_sum", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("forced_counts", default=torch.zeros(len(self.words), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, preds: Sequence[Mapping], targets: Sequence[Mapping]) -> None:
        """Count one batch (see the class docstring for the fields read)."""
        if len(preds) != len(targets):
            raise DataFormatError(f"Expected as many `preds` as `targets`, got {len(preds)} and {len(targets)}")
        for b, (pred, target) in enumerate(zip(preds, targets)):
            missing = [k for k in ("gt_box_index", "gt_box_captions", "gt_box_fact_target", "gt_box_fact_forced",
                                   "gt_box_fact_nll") if k not in pred]
            if missing:
                raise DataFormatError(f"Expected `preds[{b}]` to hold {missing} (predict with gt_box_captions and the "
                                      "model's fact_words set)")
            index = pred["gt_box_index"].tolist()
            refs = [target["captions"][i] for i in index]
            counts = fact_counts(pred["gt_box_captions"], refs, self.words)
            self.total += counts["total"]
            self.correct += counts["correct"]
            self.named += counts["named"]
            target_ids, forced = pred["gt_box_fact_target"].long().cpu(), pred["gt_box_fact_forced"].long().cpu()
            has = target_ids >= 0
            self.forced_total += int(has.sum())
            self.forced_correct += int((forced[has] == target_ids[has]).sum())
            if bool((forced[has] >= len(self.words)).any()) or bool((forced[has] < 0).any()):
                raise DataFormatError(f"Expected `preds[{b}]['gt_box_fact_forced']` to index the {len(self.words)} "
                                      f"words, got {forced[has].tolist()}")
            self.forced_counts += torch.bincount(forced[has], minlength=len(self.words)).to(self.forced_counts.device)
            self.nll_sum += float(pred["gt_box_fact_nll"].double().cpu()[has].sum())
            if self.probe_dim:
                features = pred["gt_box_probe"].float().cpu()
                if features.shape != (len(index), self.probe_dim):
                    raise DataFormatError(f"Expected `preds[{b}]['gt_box_probe']` to be [{len(index)}, "
                                          f"{self.probe_dim}], got {tuple(features.shape)}")
                fold = scene_fold(target.get("meta", {}).get("scene_token", ""))
                self.probe_features.append(features[has].to(self.device))
                self.probe_labels.append(target_ids[has].to(self.device))
                self.probe_folds.append(torch.full((int(has.sum()),), fold, dtype=torch.int64, device=self.device))

    def compute(self) -> dict[str, torch.Tensor]:
        """``<name>/accuracy``, ``/named``, ``/forced_accuracy``, ``/forced_top_share`` (the share of the forced
        choices that are the most chosen word: 1 when the captioner says one word for every object, whatever it
        sees), ``/nll``, ``/probe_accuracy``, ``/probe_variance_share`` (the share of q_ℓ's variance between the
        facts' means: how strongly the fact stands out, :func:`class_variance_share`), ``/count``, ``/forced_count``
        as 0-d float64 tensors (NaN where nothing was counted)."""
        total, forced_total = int(self.total), int(self.forced_total)
        probe = share = math.nan
        if self.probe_dim:
            features = _cat(self.probe_features, (0, self.probe_dim), torch.float32)
            labels = _cat(self.probe_labels, (0,), torch.int64)
            folds = _cat(self.probe_folds, (0,), torch.int64)
            if labels.numel():
                probe = linear_probe_accuracy(features.cpu(), labels.cpu(), folds.cpu(), len(self.words), self.ridge)
                share = class_variance_share(features.cpu(), labels.cpu(), len(self.words))
        values = {
            "accuracy": int(self.correct) / total if total else math.nan,
            "named": int(self.named) / total if total else math.nan,
            "forced_accuracy": int(self.forced_correct) / forced_total if forced_total else math.nan,
            "forced_top_share": float(self.forced_counts.max()) / forced_total if forced_total else math.nan,
            "nll": float(self.nll_sum) / forced_total if forced_total else math.nan,
            "probe_accuracy": probe,
            "probe_variance_share": share,
            "count": float(total),
            "forced_count": float(forced_total),
        }
        if not self.probe_dim:
            del values["probe_accuracy"], values["probe_variance_share"]
        return scalar_tensors({f"{self.name}/{k}": v for k, v in values.items()}, self.device)


def _cat(values: Any, empty: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    if isinstance(values, torch.Tensor):
        return values
    return torch.cat(values) if values else torch.zeros(empty, dtype=dtype)


class DetectionCaptionAgreement(Metric):
    """Does the caption of a matched detection name the detection's class? (see the functional module)

    ``update(preds, targets)`` reads ``preds[b]["matched_gt_index"]`` ``[K]``, ``["matched_labels"]`` ``[K]`` (the
    matched query's top-1 class) and ``["matched_captions"]`` (K captions from the query's predicted box) — what
    :meth:`TOD3CapLite.predict` returns with ``matched_captions`` — and ``targets[b]["labels"]``.

    Args:
        classes: detection class names for the ``agreement/subset_*`` values (e.g. the look-alike classes), or
            None for none.

    Example:
        >>> metric = DetectionCaptionAgreement()
        >>> metric.update([{"matched_gt_index": torch.tensor([0, 1]), "matched_labels": torch.tensor([0, 1]),
        ...                 "matched_captions": ["A parked car.", "A parked car."]}],
        ...               [{"labels": torch.tensor([0, 0])}])
        >>> {k: float(v) for k, v in metric.compute().items()}  # doctest: +NORMALIZE_WHITESPACE
        {'agreement/caption_follows_detector': 0.5, 'agreement/on_detector_errors': 0.0,
         'agreement/caption_correct': 1.0, 'agreement/detector_correct': 0.5, 'agreement/count': 2.0,
         'agreement/detector_errors': 1.0}
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False
    _KINDS = ("all", "subset")
    _COUNTS = ("checked", "follows", "errors", "follows_on_errors", "caption_correct", "detector_correct")

    def __init__(self, classes: Sequence[str] | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.subset = None if classes is None else {class_index(c) for c in classes}
        for kind in self._KINDS:
            for count in self._COUNTS:
                self.add_state(f"{kind}_{count}", default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, preds: Sequence[Mapping], targets: Sequence[Mapping]) -> None:
        """Count one batch (see the class docstring for the fields read)."""
        if len(preds) != len(targets):
            raise DataFormatError(f"Expected as many `preds` as `targets`, got {len(preds)} and {len(targets)}")
        for b, (pred, target) in enumerate(zip(preds, targets)):
            for key in ("matched_gt_index", "matched_labels", "matched_captions"):
                if key not in pred:
                    raise DataFormatError(f"Expected `preds[{b}]` to hold `{key}` (predict with matched_captions)")
            gt_labels = target["labels"].tolist()
            for g, det, caption in zip(pred["matched_gt_index"].tolist(), pred["matched_labels"].tolist(),
                                       pred["matched_captions"]):
                said = class_index(parse_caption(caption).label)
                if said < 0:
                    continue  # the caption names no class: not checkable
                kinds = ["all"] + (["subset"] if self.subset is not None and gt_labels[g] in self.subset else [])
                for kind in kinds:
                    self._add(kind, "checked")
                    self._add(kind, "follows", said == det)
                    self._add(kind, "caption_correct", said == gt_labels[g])
                    self._add(kind, "detector_correct", det == gt_labels[g])
                    if det != gt_labels[g]:
                        self._add(kind, "errors")
                        self._add(kind, "follows_on_errors", said == det)

    def _add(self, kind: str, count: str, value: bool = True) -> None:
        name = f"{kind}_{count}"
        setattr(self, name, getattr(self, name) + int(value))

    def compute(self) -> dict[str, torch.Tensor]:
        """``agreement/caption_follows_detector``, ``/on_detector_errors``, ``/caption_correct``,
        ``/detector_correct``, ``/count``, ``/detector_errors`` (and ``/subset_*`` with ``classes``)."""
        out: dict[str, float] = {}
        for kind in self._KINDS if self.subset is not None else ("all",):
            prefix = "agreement/" + ("" if kind == "all" else "subset_")
            c = {name: int(getattr(self, f"{kind}_{name}")) for name in self._COUNTS}
            ratio = lambda a, b: a / b if b else math.nan  # noqa: E731
            out[prefix + "caption_follows_detector"] = ratio(c["follows"], c["checked"])
            out[prefix + "on_detector_errors"] = ratio(c["follows_on_errors"], c["errors"])
            out[prefix + "caption_correct"] = ratio(c["caption_correct"], c["checked"])
            out[prefix + "detector_correct"] = ratio(c["detector_correct"], c["checked"])
            out[prefix + "count"] = float(c["checked"])
            out[prefix + "detector_errors"] = float(c["errors"])
        return scalar_tensors(out, self.device)
