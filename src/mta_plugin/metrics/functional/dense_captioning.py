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
same prediction p; it is not offered. A pair with IoU 0 is never a match. Where no
prediction and no GT of a sample has more than one positive IoU, every positive pair is
in every optimal assignment, and scipy is not called (same pairs, ties included).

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
from mta_plugin.metrics.functional._arrays import scalar_tensors
from mta_plugin.metrics.functional.bleu import corpus_bleu_array, sentence_bleu_array
from mta_plugin.metrics.functional.captions import corpus_statistics
from mta_plugin.metrics.functional.cider import sentence_cider_array
from mta_plugin.metrics.functional.iou3d import pair_iou_numpy, scale_iou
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


def _boxes(value, name: str, check_values: bool = True) -> np.ndarray:
    """Decoded boxes as a float64 ``[N, >=7]`` CPU array, checked (values: unless told not to).

    ``check_values=False`` checks the shape only: :func:`_collect` checks the values of a
    whole batch at once and, if any is bad, checks again sample by sample to name it.
    """
    boxes = torch.as_tensor(value, dtype=torch.float64)
    if boxes.ndim != 2 or boxes.shape[1] < 7 or (check_values and not torch.isfinite(boxes[:, :7]).all()):
        raise DataFormatError(f"Expected `{name}` to be finite decoded boxes [N, 9], got {tuple(boxes.shape)}")
    if check_values and len(boxes) and (boxes[:, 3:6] <= 0).any():
        raise DataFormatError(f"Expected `{name}` sizes w, l, h > 0, got {float(boxes[:, 3:6].min())}")
    return boxes.detach().cpu().numpy()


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


@dataclass
class _Batch:
    """Checked inputs of :func:`match_dense_captions`, one entry per sample."""

    pred_boxes: list[np.ndarray]
    gt_boxes: list[np.ndarray]
    pred_captions: list[list[str]]
    gt_captions: list[list[list[str]]]


def _collect(preds: Sequence[Mapping], targets: Sequence[Mapping], check_values: bool = False) -> _Batch:
    """Check and convert every sample, in the order ``preds[i]`` boxes, ``targets[i]`` boxes, captions.

    By default box values (finite, sizes > 0) are checked once for the whole batch (one
    numpy pass instead of four torch calls per sample); when that finds a bad value, or a
    sample fails another check, the batch is checked again sample by sample with values,
    so the error raised is the one of the first sample and field at fault.
    """
    batch = _Batch([], [], [], [])
    try:
        for i, (pred, target) in enumerate(zip(preds, targets)):
            batch.pred_boxes.append(_boxes(_field(pred, "boxes", f"preds[{i}]"), f"preds[{i}]['boxes']",
                                           check_values))
            batch.gt_boxes.append(_boxes(_field(target, "boxes", f"targets[{i}]"), f"targets[{i}]['boxes']",
                                         check_values))
            batch.pred_captions.append(_captions(_field(pred, "captions", f"preds[{i}]"), len(batch.pred_boxes[-1]),
                                                 f"preds[{i}]['captions']", nested=False))
            batch.gt_captions.append(_captions(_field(target, "captions", f"targets[{i}]"), len(batch.gt_boxes[-1]),
                                               f"targets[{i}]['captions']", nested=True))
    except Exception:  # any failure: check again sample by sample to raise the first one in order
        if check_values:
            raise
        return _collect(preds, targets, check_values=True)
    if not check_values and not _values_ok(batch.pred_boxes + batch.gt_boxes):
        return _collect(preds, targets, check_values=True)
    return batch


def _values_ok(boxes: list[np.ndarray]) -> bool:
    """Whether every box is finite in ``x..yaw`` with sizes ``w, l, h > 0`` (one pass over the batch)."""
    if not boxes:
        return True
    values = np.concatenate([b[:, :7] for b in boxes])
    return bool(np.isfinite(values).all() and (values[:, 3:6] > 0).all())


_PAD_BUDGET = 1 << 18  # padded (sample, pred, GT) cells per group in _near_pairs: bounds memory


def _sample_groups(n_pred: np.ndarray, n_gt: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive ``[lo, hi)`` runs of samples whose padded pred x GT grid fits :data:`_PAD_BUDGET`."""
    groups, lo, max_p, max_g = [], 0, 0, 0
    for s in range(len(n_pred)):
        p, g = max(max_p, n_pred[s]), max(max_g, n_gt[s])
        if s > lo and (s + 1 - lo) * p * g > _PAD_BUDGET:
            groups.append((lo, s))
            lo, p, g = s, n_pred[s], n_gt[s]
        max_p, max_g = p, g
    groups.append((lo, len(n_pred)))
    return groups


_FAR = 1e300  # x of padding slots: predictions at +_FAR, GT at -_FAR, so no padding pair is ever near


def _padded(boxes: list[np.ndarray], width: int, far: float) -> np.ndarray:
    """``[7, S, width]`` stack of per-sample ``[n, >=7]`` boxes, one row per box field.

    Padding slots have ``x = far`` and zero elsewhere. Field-major, so each field of all
    samples is one contiguous ``[S, width]`` array for the broadcasts of :func:`_near_pairs`.
    """
    out = np.zeros((7, len(boxes), width))
    out[0] = far
    for s, b in enumerate(boxes):
        out[:, s, :len(b)] = b[:, :7].T
    return out


def _near_pairs(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sample, pred row, GT row) of every same-sample pair whose BEV circumcircles touch.

    Args:
        pred: ``[7, S, N]`` padded predicted boxes of ``S`` samples (:func:`_padded`, x ``+_FAR``).
        gt: ``[7, S, M]`` padded ground-truth boxes (x ``-_FAR``).

    A pair is near when its centre gap ``hypot(dx, dy)`` is at most the sum of the two
    circumradii plus 1e-6. The gaps are taken coordinate-wise (no ``|a|^2 + |b|^2 - 2ab``
    cancellation) and ``hypot`` is only evaluated for the pairs whose ``|dx|`` and ``|dy|``
    are within the sample's largest such sum (a superset: ``hypot >= max(|dx|, |dy|)`` and
    rounding is monotone), the costly part of one broadcast pass over all grids.
    """
    radius_p, radius_g = np.hypot(pred[3], pred[4]) / 2, np.hypot(gt[3], gt[4]) / 2
    bound = ((radius_p.max(axis=1) + radius_g.max(axis=1)) + 1e-6)[:, None, None]
    dx = pred[0][:, :, None] - gt[0][:, None, :]
    dy = pred[1][:, :, None] - gt[1][:, None, :]
    flat = np.flatnonzero((np.abs(dx) <= bound) & (np.abs(dy) <= bound))
    sample, rest = np.divmod(flat, dx.shape[1] * dx.shape[2])
    rows, cols = np.divmod(rest, dx.shape[2])
    near = np.hypot(dx.ravel()[flat], dy.ravel()[flat]) <= (radius_p[sample, rows] + radius_g[sample, cols]) + 1e-6
    return sample[near], rows[near], cols[near]


def _paired_iou(pred_boxes: list[np.ndarray], gt_boxes: list[np.ndarray]) -> list[np.ndarray]:
    """Rotated IoU ``[N, M]`` of each sample's predictions x ground truth (pairs that cannot overlap: 0).

    Samples are handled in groups (:func:`_sample_groups`), each in one padded
    ``[S, N, M]`` grid: the returned matrices are views into it.
    """
    n_pred = np.array([len(p) for p in pred_boxes], dtype=np.int64)
    n_gt = np.array([len(g) for g in gt_boxes], dtype=np.int64)
    out = []
    for lo, hi in _sample_groups(n_pred, n_gt):
        width_p, width_g = int(n_pred[lo:hi].max(initial=0)), int(n_gt[lo:hi].max(initial=0))
        grid = np.zeros((hi - lo, width_p, width_g))
        if width_p and width_g:
            pred, gt = _padded(pred_boxes[lo:hi], width_p, _FAR), _padded(gt_boxes[lo:hi], width_g, -_FAR)
            sample, rows, cols = _near_pairs(pred, gt)
            for i in range(0, len(sample), 65536):  # bounds the kernel's memory
                s, r, c = sample[i:i + 65536], rows[i:i + 65536], cols[i:i + 65536]
                grid[s, r, c] = pair_iou_numpy(pred[:, s, r].T, gt[:, s, c].T)
        out += [grid[s, :n_pred[lo + s], :n_gt[lo + s]] for s in range(hi - lo)]
    return out


def _hungarian(iou: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    try:
        from scipy.optimize import linear_sum_assignment
    except ImportError as exc:  # pragma: no cover - scipy is a dependency of the metrics
        raise ModuleNotFoundError("Dense captioning needs scipy: `pip install scipy`") from exc
    return linear_sum_assignment(iou, maximize=True)


def _positive_matches(iou: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pred rows, GT cols) of the pairs with IoU > 0 in a maximum-summed-IoU one-to-one assignment.

    When no row and no column holds more than one positive IoU, every positive pair is in
    *every* optimal assignment (leaving one out loses its IoU, and its row and column can
    only be given zeros instead), so those pairs are the answer and scipy is not called:
    the result is the same as keeping the positive pairs of
    ``linear_sum_assignment(iou, maximize=True)``, ties included. Otherwise scipy decides.
    """
    positive = iou > 0
    if positive.sum(axis=0).max() <= 1 and positive.sum(axis=1).max() <= 1:
        return np.nonzero(positive)  # rows ascending, as scipy returns them
    rows, cols = _hungarian(iou)
    kept = iou[rows, cols] > 0
    return rows[kept], cols[kept]


def _paper_items(batch: _Batch) -> tuple[np.ndarray, list[str], list[list[str]]]:
    """Per GT object: its match IoU (0 if none), the matched raw caption ("" if none), its references."""
    n_gt = [len(g) for g in batch.gt_captions]
    best = np.zeros(sum(n_gt))
    cands = [""] * len(best)
    start = 0
    for iou, p_cap, m in zip(_paired_iou(batch.pred_boxes, batch.gt_boxes), batch.pred_captions, n_gt):
        if iou.size:
            rows, cols = _positive_matches(iou)
            best[start + cols] = iou[rows, cols]
            for r, c in zip(rows.tolist(), cols.tolist()):
                cands[start + c] = p_cap[r]
        start += m
    return best, cands, [r for g in batch.gt_captions for r in g]


def _tod3cap_items(batch: _Batch) -> tuple[np.ndarray, list[str], list[list[str]]]:
    """Per prediction of a sample with GT: its max-``scale_iou`` GT's IoU and references, and its caption."""
    ious, cands, refs = [], [], []
    for pb, gb, p_cap, g_cap in zip(batch.pred_boxes, batch.gt_boxes, batch.pred_captions, batch.gt_captions):
        if len(gb) == 0:
            continue  # TOD3Cap skips predictions of samples without ground truth
        iou = scale_iou(torch.from_numpy(gb), torch.from_numpy(pb)).numpy()  # [M, N]; argmax: first maximal GT
        best = iou.argmax(axis=0) if len(pb) else np.zeros(0, dtype=np.int64)
        ious.append(iou[best, np.arange(len(pb))])
        cands.extend(p_cap)
        refs.extend(g_cap[j] for j in best)
    return (np.concatenate(ious) if ious else np.zeros(0)), cands, refs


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
    batch = _collect(preds, targets)
    iou, cands, refs = (_paper_items if mode == "paper" else _tod3cap_items)(batch)
    flat = [r for rs in refs for r in rs]
    tokens = tokenize_all(flat + cands, "ptb" if mode == "paper" else "tod3cap")  # one pass over both
    tok_refs, pos = [], 0
    for rs in refs:
        tok_refs.append(tokens[pos:pos + len(rs)])
        pos += len(rs)
    return CaptionItems(iou, tokens[len(flat):], tok_refs)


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
        workers: ``1``, ``2`` (the n-gram and ROUGE-L passes on two threads) or ``None`` (2 on a
            large set when a core is idle); the values do not depend on it.

    Returns:
        ``{"BLEU-1@0.25": ..., "CIDEr@0.5": ..., ...}`` floats (:func:`dense_captioning` gives them as
        0-d tensors).
    """
    check_dense_options(iou_thresholds, scorers, mode)
    meteor = meteor if "meteor" in scorers else None
    names = _names(scorers, meteor is not None)
    total = len(items.iou)
    out: dict[str, float] = {}
    if mode == "paper":
        on = items.iou >= min(iou_thresholds)
        # an item below every threshold scores 0 whatever its caption: score it as empty (its
        # references still count in CIDEr-D's document frequencies, and every value stays the same)
        scored = CaptionItems(items.iou, [c if keep else "" for c, keep in zip(items.candidates, on.tolist())],
                              items.references)
        per = _sentence_scores(scored, scorers, on, meteor, workers) if total else {}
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
) -> dict[str, torch.Tensor]:
    """Dense-captioning m@IoU=k of a whole evaluation set.

    Args:
        preds: per sample ``{"boxes": [N, 9], "captions": list[str] (N)}``.
        targets: per sample ``{"boxes": [M, 9], "captions": list[str] or list[list[str]] (M)}``.
        iou_thresholds: the ``k`` values.
        scorers: any of ``"bleu"``, ``"cider"``, ``"rouge"``, ``"meteor"``.
        mode: ``"paper"`` or ``"tod3cap_compat"``.
        on_missing_meteor: ``"warn"`` (skip METEOR without Java) or ``"raise"``.
        workers: threads for the scorers (see :func:`score_dense_captions`).

    Returns:
        A flat dict of 0-d float64 tensors, e.g. ``"CIDEr@0.5"``, the values the ``DenseCaptioning``
        class computes.

    Example:
        >>> box = torch.tensor([[5.0, 0, 0, 2, 4, 1.5, 0, 0, 0]])
        >>> out = dense_captioning([{"boxes": box, "captions": ["a red car"]}],
        ...                        [{"boxes": box, "captions": ["a red car"]}], scorers=("bleu",))
        >>> out["BLEU-3@0.5"]
        tensor(1.0000, dtype=torch.float64)
    """
    check_dense_options(iou_thresholds, scorers, mode)
    use_meteor = "meteor" in scorers and meteor_available(on_missing_meteor)
    items = match_dense_captions(preds, targets, mode)
    return scalar_tensors(score_dense_captions(items, iou_thresholds, scorers, mode,
                                               shared_meteor_scorer() if use_meteor else None, workers))


__all__ = ["CaptionItems", "dense_captioning", "match_dense_captions", "score_dense_captions",
           "meteor_available"]
