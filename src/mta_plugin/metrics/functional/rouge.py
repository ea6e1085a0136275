"""ROUGE-L exactly as pycocoevalcap's ``Rouge`` (``beta = 1.2``, max precision and recall over refs).

Tokens are ``str.split(" ")`` as in pycocoevalcap (an empty caption is one empty token).
The longest common subsequence uses the bit-parallel recurrence of Allison and Dix
(1986) on Python integers: one pass over the hypothesis per reference, instead of the
O(n * m) table of pycocoevalcap, with the same integer result.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mta_plugin.errors import MTAConfigError
from mta_plugin.metrics.functional._inputs import caption_inputs


def _match_masks(tokens: list[str]) -> dict[str, int]:
    masks: dict[str, int] = {}
    for i, token in enumerate(tokens):
        masks[token] = masks.get(token, 0) | (1 << i)
    return masks


def lcs_length(a: list[str], masks_b: dict[str, int]) -> int:
    """Length of the longest common subsequence of ``a`` and the sequence behind ``masks_b``.

    Args:
        a: first token sequence.
        masks_b: for each token of the second sequence, the bit mask of its positions.

    Returns:
        The LCS length.

    Example:
        >>> lcs_length("a b c d".split(), _match_masks("b d a c".split()))
        2
    """
    row = 0
    for token in a:
        match = masks_b.get(token)
        if match is None:
            continue  # a token absent from b leaves the row unchanged
        x = row | match
        row = x & ((x - ((row << 1) | 1)) ^ x)
    return row.bit_count()


def sentence_rouge_array(hyps: list[str], refs: list[list[str]], beta: float = 1.2) -> np.ndarray:
    """Per-sample ROUGE-L on tokenized captions, ``[N]``."""
    mask_cache: dict[str, tuple[dict[str, int], int]] = {}
    pair_cache: dict[tuple[str, str], int] = {}
    beta2 = beta**2
    scores = np.zeros(len(hyps), dtype=np.float64)
    for i, (hyp, ref_list) in enumerate(zip(hyps, refs)):
        token_c = hyp.split(" ")
        prec_max = rec_max = 0.0
        for ref in ref_list:
            cached = mask_cache.get(ref)
            if cached is None:
                tokens_r = ref.split(" ")
                cached = mask_cache[ref] = (_match_masks(tokens_r), len(tokens_r))
            key = (hyp, ref)
            lcs = pair_cache.get(key)
            if lcs is None:
                lcs = pair_cache[key] = lcs_length(token_c, cached[0])
            prec_max = max(prec_max, lcs / float(len(token_c)))
            rec_max = max(rec_max, lcs / float(cached[1]))
        if prec_max != 0 and rec_max != 0:
            scores[i] = ((1 + beta2) * prec_max * rec_max) / float(rec_max + beta2 * prec_max)
    return scores


def _check_beta(beta: float) -> None:
    if not isinstance(beta, (int, float)) or isinstance(beta, bool) or not beta > 0:
        raise MTAConfigError(f"Expected `beta` to be a positive number, got {beta!r}")


def rouge_l(
    preds: Sequence[str],
    target: Sequence[str] | Sequence[Sequence[str]],
    beta: float = 1.2,
    tokenizer: str = "ptb",
) -> torch.Tensor:
    """Mean ROUGE-L over the samples, as pycocoevalcap.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample.
        beta: recall weight of the F-measure.
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.

    Returns:
        A float64 scalar tensor.

    Example:
        >>> round(float(rouge_l(["a red car parked"], [["a car is parked"]])), 4)
        0.75
    """
    scores = sentence_rouge_l(preds, target, beta, tokenizer)
    return scores.mean() if len(scores) else torch.tensor(0.0, dtype=torch.float64)


def sentence_rouge_l(
    preds: Sequence[str],
    target: Sequence[str] | Sequence[Sequence[str]],
    beta: float = 1.2,
    tokenizer: str = "ptb",
) -> torch.Tensor:
    """Per-sample ROUGE-L, as pycocoevalcap's second return value.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample.
        beta: recall weight of the F-measure.
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.

    Returns:
        A float64 tensor ``[N]``.
    """
    _check_beta(beta)
    hyps, refs = caption_inputs(preds, target, tokenizer)
    return torch.from_numpy(sentence_rouge_array(hyps, refs, float(beta)))
