"""Readouts of one fact and of detection-caption agreement: the functional twins of ``FactReadout`` and
``DetectionCaptionAgreement`` (the positive control of MTA, ``experiment=positive_control``).

A template metric (CIDEr, NLL averaged over every caption token) cannot see whether an alignment loss taught the
captioner a fact that only the image shows: the fact is one word among twenty. These readouts look at that one
fact, three ways, on the GT objects captioned from their GT boxes (:meth:`TOD3CapLite.predict` with
``gt_box_captions``):

* ``<fact>/accuracy``: the generated caption names the GT caption's fact word (a caption naming none is wrong;
  chance ``1 / len(words)`` for a captioner that always names one at random), with ``<fact>/named`` the share of
  captions naming any;
* ``<fact>/forced_accuracy`` and ``<fact>/nll``: teacher-forced at the position of the fact word, the word the
  captioner ranks first among the fact words, and the cross-entropy of the right one (nats);
* ``<fact>/probe_accuracy``: a linear probe of the fact on the probed Q-Former object token (BLA's q_ℓ):
  ridge regression onto the one-hot fact (standardised features, ``ridge`` penalty), two folds split by
  scene (objects of one scene never in both), the accuracy of the held-out fold averaged over both.

Detection-caption agreement (what DCA acts on) takes one caption per *matched detection*: each captioned GT
object's nearest query (predicted centre within ``match_distance`` metres), captioned from that query's
predicted box, against that query's top-1 class:

* ``agreement/caption_follows_detector``: the caption's class (:func:`parse_caption`) is the detection's class;
* ``agreement/on_detector_errors``: the same on the objects whose detected class is not the GT class (does the
  caption follow the detector, or see for itself?);
* ``agreement/caption_correct`` and ``agreement/detector_correct``: caption's and detection's class against GT;
* with ``classes``, ``agreement/subset_*`` the same restricted to GT objects of those classes.

Example:
    >>> counts = fact_counts(["A red car.", "A car."], ["A red car.", "A blue car."], ("red", "blue"))
    >>> counts["correct"], counts["total"], counts["named"]
    (1, 2, 1)
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence

import torch

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.errors import DataFormatError


def fact_word(text: str, words: Sequence[str]) -> str | None:
    """The first of ``words`` that ``text`` names (lower-case whole words), ``None`` if none."""
    vocabulary = set(words)
    for token in _words(text):
        if token in vocabulary:
            return token
    return None


def _words(text: str) -> list[str]:
    out, current = [], []
    for ch in text.lower():
        if ch.isalnum():
            current.append(ch)
        elif current:
            out.append("".join(current))
            current = []
    if current:
        out.append("".join(current))
    return out


def fact_counts(generated: Sequence[str], references: Sequence[str], words: Sequence[str]) -> dict[str, int]:
    """``total`` references naming a fact word, ``correct`` captions naming the same one, ``named`` naming any."""
    if len(generated) != len(references):
        raise DataFormatError(f"Expected as many generated captions as references, got {len(generated)} and "
                              f"{len(references)}")
    total = correct = named = 0
    for gen, ref in zip(generated, references):
        want = fact_word(ref, words)
        if want is None:
            continue
        got = fact_word(gen, words)
        total += 1
        named += got is not None
        correct += got == want
    return {"total": total, "correct": correct, "named": named}


def scene_fold(scene_token: str) -> int:
    """The probe fold (0 or 1) of a scene: a stable hash, so one scene's objects stay in one fold."""
    return zlib.crc32(str(scene_token).encode("utf-8")) % 2


def class_variance_share(features: torch.Tensor, labels: torch.Tensor, num_classes: int) -> float:
    """The share of the features' total variance that lies between the classes' means (0: the classes are not told
    apart by any direction of their means; 1: every feature sits on its class mean): how strongly a fact stands out
    in a feature, where a probe's accuracy says only whether it can be read at all. NaN without rows.

    Example:
        >>> x = torch.tensor([[0.0, 1.0], [0.0, -1.0], [2.0, 1.0], [2.0, -1.0]]); y = torch.tensor([0, 0, 1, 1])
        >>> class_variance_share(x, y, 2)  # between: 4 · 1² = 4; total: 4 + 4 = 8
        0.5
    """
    if features.dim() != 2 or labels.shape != features.shape[:1]:
        raise DataFormatError(f"Expected features [N, D] and labels [N], got {tuple(features.shape)} and "
                              f"{tuple(labels.shape)}")
    if features.shape[0] == 0:
        return math.nan
    x, y = features.double(), labels.long()
    mean = x.mean(0)
    total = float(((x - mean) ** 2).sum())
    between = sum(float(((x[y == c].mean(0) - mean) ** 2).sum()) * int((y == c).sum())
                  for c in range(num_classes) if bool((y == c).any()))
    return between / total if total > 0 else math.nan


def linear_probe_accuracy(
    features: torch.Tensor, labels: torch.Tensor, folds: torch.Tensor, num_classes: int, ridge: float = 1.0
) -> float:
    """Two-fold accuracy of a ridge-regression probe of ``labels`` ``[N]`` (``0..num_classes-1``) on ``features``
    ``[N, D]``, trained on one fold (``folds`` ``[N]`` in {0, 1}) and scored on the other, averaged; NaN if a fold
    is empty.

    Example:
        >>> x = torch.tensor([[0.0], [0.1], [1.0], [1.1]]); y = torch.tensor([0, 0, 1, 1])
        >>> linear_probe_accuracy(x, y, torch.tensor([0, 1, 0, 1]), 2, ridge=1e-3)
        1.0
    """
    if features.dim() != 2 or features.shape[0] != labels.shape[0] or labels.shape != folds.shape:
        raise DataFormatError(f"Expected features [N, D], labels [N] and folds [N], got {tuple(features.shape)}, "
                              f"{tuple(labels.shape)} and {tuple(folds.shape)}")
    x, y = features.double(), labels.long()
    scores = []
    for test in (0, 1):
        train_rows, test_rows = folds != test, folds == test
        if not bool(train_rows.any()) or not bool(test_rows.any()):
            return math.nan
        mean = x[train_rows].mean(0)
        std = x[train_rows].std(0, unbiased=False).clamp_min(1e-8)
        xt = torch.cat([(x[train_rows] - mean) / std, torch.ones(int(train_rows.sum()), 1, dtype=x.dtype)], 1)
        onehot = torch.nn.functional.one_hot(y[train_rows], num_classes).double()
        penalty = ridge * torch.eye(xt.shape[1], dtype=x.dtype)
        penalty[-1, -1] = 0.0  # the bias is not penalised
        weight = torch.linalg.solve(xt.T @ xt + penalty, xt.T @ onehot)
        xs = torch.cat([(x[test_rows] - mean) / std, torch.ones(int(test_rows.sum()), 1, dtype=x.dtype)], 1)
        scores.append(float(((xs @ weight).argmax(1) == y[test_rows]).double().mean()))
    return sum(scores) / len(scores)


def class_index(name: str | None) -> int:
    """Index of a detection class name in :data:`DETECTION_CLASSES`, -1 for None."""
    return DETECTION_CLASSES.index(name) if name is not None else -1
