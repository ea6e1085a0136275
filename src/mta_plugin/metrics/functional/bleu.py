"""BLEU-1..n exactly as pycocoevalcap's ``BleuScorer`` (``option='closest'``), vectorised.

Corpus BLEU sums clipped n-gram matches and lengths over all samples; the brevity
penalty uses, per sample, the reference length closest to the hypothesis length (ties
go to the shorter reference). Sentence BLEU uses the same formula per sample, with
pycocoevalcap's smoothing constants ``tiny = 1e-15`` and ``small = 1e-9``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mta_plugin.errors import MTAConfigError
from mta_plugin.metrics.functional._inputs import caption_inputs
from mta_plugin.metrics.functional._ngrams import CorpusNgrams, corpus_ngrams

_TINY = 1e-15
_SMALL = 1e-9


def _bleu_statistics(corpus: CorpusNgrams, n_gram: int) -> tuple[np.ndarray, ...]:
    """Per-sample ``(correct [I, n], guess [I, n], testlen [I], reflen [I])``."""
    testlen = corpus.lengths[corpus.hyp_sentence]
    guess = np.maximum(0, testlen[:, None] - np.arange(n_gram)[None, :])
    correct = corpus.match_statistics()[0][:, :n_gram]
    # closest reference length, ties to the shorter one: min over (|l - t|, l)
    ref_item, _, ref_sentence = corpus.item_refs()
    ref_len = corpus.lengths[ref_sentence]
    gap = np.abs(ref_len - testlen[ref_item])
    best = np.lexsort((ref_len, gap, ref_item))
    first = np.ones(len(best), dtype=bool)
    first[1:] = ref_item[best][1:] != ref_item[best][:-1]
    reflen = ref_len[best[first]]
    return correct, guess.astype(np.float64), testlen, reflen


def _bleu_from_counts(correct, guess, testlen, reflen, n_gram: int) -> np.ndarray:
    """pycocoevalcap's BLEU formula on counts of shape ``[..., n]`` (same operation order)."""
    scores = np.empty(correct.shape, dtype=np.float64)
    bleu = np.ones(correct.shape[:-1], dtype=np.float64)
    for k in range(n_gram):
        bleu = bleu * ((correct[..., k].astype(np.float64) + _TINY) / (guess[..., k] + _SMALL))
        scores[..., k] = bleu ** (1.0 / (k + 1))
    ratio = (np.asarray(testlen, dtype=np.float64) + _TINY) / (np.asarray(reflen, dtype=np.float64) + _SMALL)
    with np.errstate(over="ignore", divide="ignore"):
        penalty = np.where(ratio < 1, np.exp(1 - 1 / ratio), 1.0)
    return scores * penalty[..., None]


def sentence_bleu_array(corpus: CorpusNgrams, n_gram: int = 4) -> np.ndarray:
    """Per-sample BLEU-1..n, ``[I, n]`` (pycocoevalcap's second return value)."""
    correct, guess, testlen, reflen = _bleu_statistics(corpus, n_gram)
    return _bleu_from_counts(correct, guess, testlen, reflen, n_gram)


def corpus_bleu_array(corpus: CorpusNgrams, n_gram: int = 4) -> np.ndarray:
    """Corpus BLEU-1..n, ``[n]`` (pycocoevalcap's first return value)."""
    correct, guess, testlen, reflen = _bleu_statistics(corpus, n_gram)
    return _bleu_from_counts(
        correct.sum(axis=0), guess.sum(axis=0), testlen.sum(), reflen.sum(), n_gram
    )


def _check_n_gram(n_gram: int) -> None:
    if not isinstance(n_gram, int) or isinstance(n_gram, bool) or not 1 <= n_gram <= 4:
        raise MTAConfigError(f"Expected `n_gram` to be an int in 1..4, got {n_gram!r}")


def bleu_score(
    preds: Sequence[str],
    target: Sequence[str] | Sequence[Sequence[str]],
    n_gram: int = 4,
    tokenizer: str = "ptb",
) -> torch.Tensor:
    """Corpus BLEU-``n_gram`` as pycocoevalcap computes it.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample.
        n_gram: the BLEU order (1..4).
        tokenizer: ``"ptb"`` (pycocoevalcap's tokenization), ``"tod3cap"`` or ``"none"``.

    Returns:
        A float64 scalar tensor.

    Example:
        >>> round(float(bleu_score(["a red car is parked"], [["a red car is parked here"]], 2)), 4)
        0.8187
    """
    _check_n_gram(n_gram)
    hyps, refs = caption_inputs(preds, target, tokenizer)
    corpus = corpus_ngrams(hyps, refs, n_gram)
    return torch.tensor(corpus_bleu_array(corpus, n_gram)[n_gram - 1], dtype=torch.float64)


def sentence_bleu_scores(
    preds: Sequence[str],
    target: Sequence[str] | Sequence[Sequence[str]],
    n_gram: int = 4,
    tokenizer: str = "ptb",
) -> torch.Tensor:
    """Per-sample BLEU-1..``n_gram`` as pycocoevalcap's second return value.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample.
        n_gram: the highest BLEU order (1..4).
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.

    Returns:
        A float64 tensor ``[N, n_gram]``.
    """
    _check_n_gram(n_gram)
    hyps, refs = caption_inputs(preds, target, tokenizer)
    corpus = corpus_ngrams(hyps, refs, n_gram)
    return torch.from_numpy(sentence_bleu_array(corpus, n_gram))


__all__ = ["bleu_score", "sentence_bleu_scores"]
