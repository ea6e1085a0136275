"""CIDEr-D exactly as pycocoevalcap's ``CiderScorer`` (the "CIDEr" every captioning paper reports).

TF-IDF vectors of 1..4-grams with document frequencies taken over the references of
*all* evaluated samples (never per batch), clipped similarity ``min(h, r) * r``, a
Gaussian length penalty with ``sigma = 6`` and a factor 10. As in pycocoevalcap the
"length" in the penalty counts bigrams, and a corpus with a single sample scores 0
(``log(1) = 0`` document weight).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mta_plugin.errors import MTAConfigError
from mta_plugin.metrics.functional._inputs import caption_inputs
from mta_plugin.metrics.functional._ngrams import CorpusNgrams, corpus_ngrams


def sentence_cider_array(corpus: CorpusNgrams, sigma: float = 6.0) -> np.ndarray:
    """Per-sample CIDEr-D, ``[I]`` (pycocoevalcap's second return value)."""
    n, items = corpus.max_n, corpus.num_items
    norms = corpus.sentence_norms()
    _, val = corpus.match_statistics()
    width = val.shape[1]
    refs_per_set = np.diff(corpus.refset_offsets)
    # norms and length penalty of every (item, reference) pair
    ref_item, ref_pos, ref_sentence = corpus.item_refs()
    norm_h = norms[corpus.hyp_sentence[ref_item]]
    norm_r = norms[ref_sentence]
    pair_val = val[ref_item, ref_pos]
    both = (norm_h != 0) & (norm_r != 0)
    pair_val = np.where(both, pair_val / np.where(both, norm_h * norm_r, 1.0), pair_val)
    bigrams = np.maximum(corpus.lengths - 1, 0).astype(np.float64)
    delta = bigrams[corpus.hyp_sentence[ref_item]] - bigrams[ref_sentence]
    pair_val = pair_val * (np.e ** (-(delta**2) / (2 * sigma**2)))[:, None]
    per_item = np.zeros((items, n))
    for j in range(width):  # add references in their order, as pycocoevalcap's `score +=`
        sel = ref_pos == j
        per_item[ref_item[sel]] += pair_val[sel]
    num_refs = refs_per_set[corpus.item_refset] if items else np.zeros(0)
    return per_item.mean(axis=1) / np.maximum(num_refs, 1) * 10.0


def _check_sigma(sigma: float) -> None:
    if not isinstance(sigma, (int, float)) or isinstance(sigma, bool) or not sigma > 0:
        raise MTAConfigError(f"Expected `sigma` to be a positive number, got {sigma!r}")


def cider_d(
    preds: Sequence[str],
    target: Sequence[str] | Sequence[Sequence[str]],
    sigma: float = 6.0,
    tokenizer: str = "ptb",
) -> torch.Tensor:
    """Mean CIDEr-D over the samples, document frequencies from all of ``target``.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample.
        sigma: standard deviation of the length penalty.
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.

    Returns:
        A float64 scalar tensor.

    Example:
        >>> preds = ["a red car", "a man walks", "a bus"]
        >>> target = [["a red car"], ["a man is walking"], ["a white bus"]]
        >>> round(float(cider_d(preds, target)), 4)
        3.7522
    """
    return sentence_cider_d(preds, target, sigma, tokenizer).mean() if len(preds) else torch.tensor(
        0.0, dtype=torch.float64)


def sentence_cider_d(
    preds: Sequence[str],
    target: Sequence[str] | Sequence[Sequence[str]],
    sigma: float = 6.0,
    tokenizer: str = "ptb",
) -> torch.Tensor:
    """Per-sample CIDEr-D, document frequencies from all of ``target``.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample.
        sigma: standard deviation of the length penalty.
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.

    Returns:
        A float64 tensor ``[N]``.
    """
    _check_sigma(sigma)
    hyps, refs = caption_inputs(preds, target, tokenizer)
    return torch.from_numpy(sentence_cider_array(corpus_ngrams(hyps, refs, 4), float(sigma)))
