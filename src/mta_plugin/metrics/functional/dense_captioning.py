"""Dense-captioning m@IoU=k: the paper's definition and TOD3Cap's released evaluation.

======================  ==========================================  ==========================================
                        ``mode="paper"`` (default)                  ``mode="tod3cap_compat"``
======================  ==========================================  ==========================================
IoU                     rotated 3D IoU (BEV polygon x height)       nuScenes ``scale_iou`` (sizes only)
matching                one-to-one, Hungarian on IoU per sample     each prediction to its max-IoU GT (first
                                                                    of equal ones), many to one allowed
items                   every ground-truth object                   every prediction in a sample with GT
threshold               ``IoU >= k``                                ``IoU > k``
score per item          sentence score of the matched caption       corpus score over the items above k
                        (0 if unmatched or ``IoU < k``)             (BLEU corpus-level, CIDEr-D DF over them)
normalisation           mean over the N ground-truth objects        x (items above k) / (all items)
tokenizer               PTB (as pycocoevalcap)                      whitespace, drop "," and "." tokens
======================  ==========================================  ==========================================

**How GT and predictions are paired in paper mode.** Per sample, one Hungarian
assignment on the rotated-IoU matrix (``scipy.optimize.linear_sum_assignment``,
maximising) pairs every ground-truth object with at most one prediction and every
prediction with at most one GT, so that the *summed* IoU is largest. A GT can therefore
lose its own best prediction to a neighbour. Worked example (boxes 2 m long, 1 m wide
and high, heading 0, on one line; IoU of two such boxes ``d`` apart is ``(2 - d) / (2 + d)``):

==========  =========  ===================  ===================
            centre x   IoU with GT A (x=0)  IoU with GT B (x=1.2)
==========  =========  ===================  ===================
pred p      0.2        9/11 = 0.818         1/3 = 0.333
pred q      -0.4       2/3 = 0.667          1/9 = 0.111
==========  =========  ===================  ===================

p is A's best prediction, but p->A, q->B sums to 0.929 and p->B, q->A to 1.0: A is
scored with q's caption (IoU 0.667) and B with p's (IoU 0.333, so B counts at k = 0.25
and scores 0 at k = 0.5). "Each GT takes its best-IoU prediction" would give A and B the
same prediction p; it is not offered. A pair with IoU 0 is never a match.

In paper mode CIDEr-D's document frequencies come from the references of all N ground
truth objects of the evaluated set (unmatched ones included), whatever ``k``. Values are
fractions as pycocoevalcap returns them (CIDEr 1.087 is the "108.7" of a paper table).
Range filtering by class, which TOD3Cap applies first, is up to the caller.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import chain

import numpy as np
import torch

from mta_plugin.errors import DataFormatError, MTAConfigError, MTAWarning
from mta_plugin.metrics.functional.bleu import corpus_bleu_array, sentence_bleu_array
from mta_plugin.metrics.functional.captions import corpus_statistics
from mta_plugin.metrics.functional.cider import sentence_cider_array
from mta_plugin.metrics.functional.iou3d import box_iou_3d_pairwise, scale_iou
from mta_plugin.metrics.functional.meteor import (
    MeteorScorer,
    MeteorUnavailableError,
    find_java,
    find_meteor_jar,
    shared_meteor_scorer,
)
from mta_plugin.metrics.functional.tokenize import tokenize_all

MODES = ("paper", "tod3cap_compat")
SCORERS = ("bleu", "cider", "rouge", "meteor")


@dataclass
class CaptionItems:
    """What dense-captioning scoring needs, one entry per item (GT object or TOD3Cap record).

    Attributes:
        iou: ``[I]`` IoU of the item's match (0 when unmatched).
        candidates: the matched predicted caption, tokenized ("" when unmatched).
        references: the tokenized references of the item.
    """

    iou: np.ndarray
    candidates: list[str]
    references: list[list[str]]


def check_dense_options(iou_thresholds: Sequence[float], scorers: Sequence[str], mode: str) -> None:
    """Validate the options of :func:`dense_captioning` / ``DenseCaptioning``.

    Raises:
        MTAConfigError: naming the argument at fault.
    """
    if mode not in MODES:
        raise MTAConfigError(f"Expected `mode` to be one of {MODES}, got {mode!r}")
    bad = [s for s in scorers if s not in SCORERS]
    if bad or not scorers or isinstance(scorers, str):
        raise MTAConfigError(f"Expected `scorers` to be a non-empty list from {SCORERS}, got {scorers!r}")
    if (isinstance(iou_thresholds, (str, bytes)) or not iou_thresholds
            or not all(isinstance(k, (int, float)) and 0 <= k <= 1 for k in iou_thresholds)):
        raise MTAConfigError(f"Expected `iou_thresholds` to be numbers in [0, 1], got {iou_thresholds!r}")


def meteor_available(on_missing: str = "warn") -> bool:
    """Whether METEOR can run; warn or raise with the reason when it cannot.

    Args:
        on_missing: ``"warn"`` (an :class:`~mta_plugin.errors.MTAWarning`, METEOR skipped)
            or ``"raise"``.

    Raises:
        MeteorUnavailableError: when ``on_missing="raise"`` and Java or the jar is missing.
    """
    if on_missing not in ("warn", "raise"):
        raise MTAConfigError(f"Expected `on_missing_meteor` to be 'warn' or 'raise', got {on_missing!r}")
    try:
        find_java()
        find_meteor_jar()
    except MeteorUnavailableError as exc:
        if on_missing == "raise":
            raise
        warnings.warn(f"METEOR is skipped: {exc}", MTAWarning, stacklevel=3)
        return False
    return True


def _field(record: Mapping, key: str, name: str):
    if not isinstance(record, Mapping) or key not in record:
        raise DataFormatError(f"Expected `{name}` to be a dict with '{key}', got {record!r:.80}")
    return record[key]


def _boxes(value, name: str) -> torch.Tensor:
    boxes = torch.as_tensor(value, dtype=torch.float64)
    if boxes.ndim != 2 or boxes.shape[1] < 7 or not torch.isfinite(boxes[:, :7]).all():
        raise DataFormatError(f"Expected `{name}` to be finite decoded boxes [N, 9], got {tuple(boxes.shape)}")
    if len(boxes) and (boxes[:, 3:6] <= 0).any():
        raise DataFormatError(f"Expected `{name}` sizes w, l, h > 0, got {float(boxes[:, 3:6].min())}")
    return boxes


def _all_str(values) -> bool:
    return all(issubclass(t, str) for t in set(map(type, values)))


def _captions(value, n: int, name: str, nested: bool) -> list:
    if isinstance(value, str) or len(value) != n:
        raise DataFormatError(f"Expected `{name}` to be a list of {n} captions (one per box), got {value!r:.80}")
    if not nested:
        if _all_str(value):
            return list(value)
    else:
        refs = [[c] if isinstance(c, str) else list(c) for c in value]
        if 0 not in map(len, refs) and _all_str(chain.from_iterable(refs)):
            return refs
    for i, c in enumerate(value):  # name the first bad entry
        refs = [c] if isinstance(c, str) else list(c)
        if not refs or not all(isinstance(r, str) for r in refs) or (not nested and not isinstance(c, str)):
            raise DataFormatError(f"Expected `{name}[{i}]` to be a caption string, got {c!r:.80}")
    raise AssertionError("unreachable")  # pragma: no cover


def _near_pairs(pred_boxes: list[torch.Tensor], gt_boxes: list[torch.Tensor]) -> tuple[np.ndarray, np.ndarray]:
    """Global (pred row, GT row) of every same-sample pair whose BEV circumcircles touch.

    One vectorised pass over all samples' pred x GT pairs: no per-sample torch calls.
    Centre gaps are taken coordinate-wise (no ``|a|^2 + |b|^2 - 2ab`` cancellation).
    """
    n_pred = np.array([len(p) for p in pred_boxes], dtype=np.int64)
    n_gt = np.array([len(g) for g in gt_boxes], dtype=np.int64)
    p_start, g_start = np.cumsum(n_pred) - n_pred, np.cumsum(n_gt) - n_gt
    pairs = n_pred * n_gt
    sample = np.repeat(np.arange(len(n_pred)), pairs)
    k = np.arange(int(pairs.sum()), dtype=np.int64) - np.repeat(np.cumsum(pairs) - pairs, pairs)
    rows = p_start[sample] + k // np.maximum(n_gt[sample], 1)
    cols = g_start[sample] + k % np.maximum(n_gt[sample], 1)
    if len(rows) == 0:
        return rows, cols
    p = torch.cat(pred_boxes).numpy()
    g = torch.cat(gt_boxes).numpy()
    reach = np.hypot(p[rows, 3], p[rows, 4]) / 2 + np.hypot(g[cols, 3], g[cols, 4]) / 2 + 1e-6
    near = np.hypot(p[rows, 0] - g[cols, 0], p[rows, 1] - g[cols, 1]) <= reach
    return rows[near], cols[near]


def _paired_iou(pred_boxes: list[torch.Tensor], gt_boxes: list[torch.Tensor]) -> list[np.ndarray]:
    """Rotated IoU matrices of all samples at once (pairs that cannot overlap are skipped)."""
    shapes = [(len(p), len(g)) for p, g in zip(pred_boxes, gt_boxes)]
    out = [np.zeros(shape) for shape in shapes]
    rows, cols = _near_pairs(pred_boxes, gt_boxes)
    if len(rows) == 0:
        return out
    all_p, all_g = torch.cat(pred_boxes), torch.cat(gt_boxes)
    rows_t, cols_t = torch.from_numpy(rows), torch.from_numpy(cols)
    ious = torch.cat([box_iou_3d_pairwise(all_p[rows_t[i:i + 65536]], all_g[cols_t[i:i + 65536]])
                      for i in range(0, len(rows_t), 65536)]).numpy()
    p_start = np.cumsum([0] + [s[0] for s in shapes])
    g_start = np.cumsum([0] + [s[1] for s in shapes])
    owner = np.searchsorted(p_start, rows, side="right") - 1
    bounds = np.searchsorted(owner, np.arange(len(shapes) + 1))
    for s in np.flatnonzero(np.diff(bounds)).tolist():
        lo, hi = bounds[s], bounds[s + 1]
        out[s][rows[lo:hi] - p_start[s], cols[lo:hi] - g_start[s]] = ious[lo:hi]
    return out


def _hungarian(iou: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    try:
        from scipy.optimize import linear_sum_assignment
    except ImportError as exc:  # pragma: no cover - scipy is a dependency of the metrics
        raise ModuleNotFoundError("Dense captioning needs scipy: `pip install scipy`") from exc
    return linear_sum_assignment(iou, maximize=True)


def match_dense_captions(preds: Sequence[Mapping], targets: Sequence[Mapping],
                         mode: str = "paper") -> CaptionItems:
    """Match predicted to ground-truth boxes per sample and collect the caption items.

    Args:
        preds: per sample ``{"boxes": [N, 9], "captions": list[str] (N)}``.
        targets: per sample ``{"boxes": [M, 9], "captions": list[str] or list[list[str]] (M)}``.
        mode: ``"paper"`` or ``"tod3cap_compat"`` (see the module table).

    Returns:
        The items, tokenized as the mode prescribes.

    Raises:
        DataFormatError: naming the sample and field at fault.
    """
    if mode not in MODES:
        raise MTAConfigError(f"Expected `mode` to be one of {MODES}, got {mode!r}")
    if len(preds) != len(targets):
        raise DataFormatError(f"Expected as many `preds` as `targets`, got {len(preds)} and {len(targets)}")
    p_boxes, g_boxes, p_caps, g_caps = [], [], [], []
    for i, (pred, target) in enumerate(zip(preds, targets)):
        p_boxes.append(_boxes(_field(pred, "boxes", f"preds[{i}]"), f"preds[{i}]['boxes']"))
        g_boxes.append(_boxes(_field(target, "boxes", f"targets[{i}]"), f"targets[{i}]['boxes']"))
        p_caps.append(_captions(_field(pred, "captions", f"preds[{i}]"), len(p_boxes[-1]),
                                f"preds[{i}]['captions']", nested=False))
        g_caps.append(_captions(_field(target, "captions", f"targets[{i}]"), len(g_boxes[-1]),
                                f"targets[{i}]['captions']", nested=True))
    tokenizer = "ptb" if mode == "paper" else "tod3cap"
    ious, cands, refs = [], [], []
    if mode == "paper":
        for iou, p_cap, g_cap in zip(_paired_iou(p_boxes, g_boxes), p_caps, g_caps):
            best = np.zeros(len(g_cap))
            cand = [""] * len(g_cap)
            if iou.size:
                rows, cols = _hungarian(iou)
                for r, c in zip(rows, cols):
                    if iou[r, c] > 0:
                        best[c], cand[c] = iou[r, c], p_cap[r]
            ious.append(best)
            cands.extend(cand)
            refs.extend(g_cap)
    else:
        for pb, gb, p_cap, g_cap in zip(p_boxes, g_boxes, p_caps, g_caps):
            if len(gb) == 0:
                continue  # TOD3Cap skips predictions of samples without ground truth
            iou = scale_iou(gb, pb).numpy()  # [M, N]; argmax takes the first maximal GT
            best = iou.argmax(axis=0) if len(pb) else np.zeros(0, dtype=np.int64)
            ious.append(iou[best, np.arange(len(pb))])
            cands.extend(p_cap)
            refs.extend(g_cap[j] for j in best)
    flat_refs = tokenize_all([r for rs in refs for r in rs], tokenizer)
    tok_refs, pos = [], 0
    for rs in refs:
        tok_refs.append(flat_refs[pos:pos + len(rs)])
        pos += len(rs)
    iou_all = np.concatenate(ious) if ious else np.zeros(0)
    return CaptionItems(iou_all, tokenize_all(cands, tokenizer), tok_refs)


def _sentence_scores(items: CaptionItems, scorers: Sequence[str], meteor_on: np.ndarray | None,
                     meteor: MeteorScorer | None, workers: int | None) -> dict[str, np.ndarray]:
    corpus, rouge = corpus_statistics(items.candidates, items.references, scorers, workers)
    out: dict[str, np.ndarray] = {}
    if corpus is not None:
        if "bleu" in scorers:
            bleu = sentence_bleu_array(corpus, 4)
            out.update({f"BLEU-{k + 1}": bleu[:, k] for k in range(4)})
        if "cider" in scorers:
            out["CIDEr"] = sentence_cider_array(corpus)
    if rouge is not None:
        out["ROUGE-L"] = rouge
    if meteor is not None:
        values = np.zeros(len(items.iou))
        chosen = np.nonzero(meteor_on)[0]
        _, per = meteor.score([items.candidates[i] for i in chosen], [items.references[i] for i in chosen])
        values[chosen] = per
        out["METEOR"] = values
    return out


def _corpus_scores(cands: list[str], refs: list[list[str]], scorers: Sequence[str],
                   meteor: MeteorScorer | None, workers: int | None) -> dict[str, float]:
    corpus, rouge = corpus_statistics(cands, refs, scorers, workers)
    out: dict[str, float] = {}
    if corpus is not None:
        if "bleu" in scorers:
            out.update({f"BLEU-{k + 1}": float(v) for k, v in enumerate(corpus_bleu_array(corpus, 4))})
        if "cider" in scorers:
            out["CIDEr"] = float(np.mean(sentence_cider_array(corpus)))
    if rouge is not None:
        out["ROUGE-L"] = float(np.mean(rouge))
    if meteor is not None:
        out["METEOR"] = meteor.score(cands, refs)[0]
    return out


def _names(scorers: Sequence[str], with_meteor: bool) -> list[str]:
    names = []
    for s in scorers:
        if s == "bleu":
            names += [f"BLEU-{k}" for k in range(1, 5)]
        elif s == "meteor":
            names += ["METEOR"] if with_meteor else []
        else:
            names.append({"cider": "CIDEr", "rouge": "ROUGE-L"}[s])
    return names


def score_dense_captions(items: CaptionItems, iou_thresholds: Sequence[float] = (0.25, 0.5),
                         scorers: Sequence[str] = SCORERS, mode: str = "paper",
                         meteor: MeteorScorer | None = None, workers: int | None = None) -> dict[str, float]:
    """m@IoU=k of matched caption items (see the module table for the two modes).

    Args:
        items: from :func:`match_dense_captions` (all samples, all ranks).
        iou_thresholds: the ``k`` values.
        scorers: any of ``"bleu"``, ``"cider"``, ``"rouge"``, ``"meteor"``.
        mode: ``"paper"`` or ``"tod3cap_compat"``.
        meteor: the METEOR process; ``None`` leaves METEOR out even if listed.
        workers: ``1``, ``2`` (ROUGE-L in a forked process) or ``None`` (2 on a large set
            when a core is idle); the values do not depend on it.

    Returns:
        ``{"BLEU-1@0.25": ..., "CIDEr@0.5": ..., ...}`` floats.
    """
    check_dense_options(iou_thresholds, scorers, mode)
    meteor = meteor if "meteor" in scorers else None
    names = _names(scorers, meteor is not None)
    total = len(items.iou)
    out: dict[str, float] = {}
    if mode == "paper":
        on = items.iou >= min(iou_thresholds)
        per = _sentence_scores(items, scorers, on, meteor, workers) if total else {}
        for k in iou_thresholds:
            mask = items.iou >= k
            for name in names:
                out[f"{name}@{k:g}"] = float((per[name] * mask).sum() / total) if total else 0.0
        return out
    for k in iou_thresholds:
        chosen = np.nonzero(items.iou > k)[0]
        if len(chosen) == 0:
            out.update({f"{name}@{k:g}": 0.0 for name in names})
            continue
        scores = _corpus_scores([items.candidates[i] for i in chosen],
                                [items.references[i] for i in chosen], scorers, meteor, workers)
        out.update({f"{name}@{k:g}": scores[name] * len(chosen) / total for name in names})
    return out


def dense_captioning(
    preds: Sequence[Mapping],
    targets: Sequence[Mapping],
    iou_thresholds: Sequence[float] = (0.25, 0.5),
    scorers: Sequence[str] = SCORERS,
    mode: str = "paper",
    on_missing_meteor: str = "warn",
    workers: int | None = None,
) -> dict[str, float]:
    """Dense-captioning m@IoU=k of a whole evaluation set.

    Args:
        preds: per sample ``{"boxes": [N, 9], "captions": list[str] (N)}``.
        targets: per sample ``{"boxes": [M, 9], "captions": list[str] or list[list[str]] (M)}``.
        iou_thresholds: the ``k`` values.
        scorers: any of ``"bleu"``, ``"cider"``, ``"rouge"``, ``"meteor"``.
        mode: ``"paper"`` or ``"tod3cap_compat"``.
        on_missing_meteor: ``"warn"`` (skip METEOR without Java) or ``"raise"``.
        workers: processes for the scorers (see :func:`score_dense_captions`).

    Returns:
        A flat dict of floats, e.g. ``"CIDEr@0.5"`` (the ``DenseCaptioning`` class gives the
        same values as 0-d tensors).

    Example:
        >>> box = torch.tensor([[5.0, 0, 0, 2, 4, 1.5, 0, 0, 0]])
        >>> out = dense_captioning([{"boxes": box, "captions": ["a red car"]}],
        ...                        [{"boxes": box, "captions": ["a red car"]}], scorers=("bleu",))
        >>> round(out["BLEU-3@0.5"], 4)
        1.0
    """
    check_dense_options(iou_thresholds, scorers, mode)
    use_meteor = "meteor" in scorers and meteor_available(on_missing_meteor)
    items = match_dense_captions(preds, targets, mode)
    return score_dense_captions(items, iou_thresholds, scorers, mode,
                                shared_meteor_scorer() if use_meteor else None, workers)


__all__ = ["CaptionItems", "dense_captioning", "match_dense_captions", "score_dense_captions",
           "meteor_available"]
