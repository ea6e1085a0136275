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


def _tfidf(corpus: CorpusNgrams) -> tuple[np.ndarray, np.ndarray]:
    """TF-IDF value of every entry and the L2 norm per (distinct sentence, order)."""
    keys, _, _ = corpus.ref_item_ngrams()
    document_frequency = np.bincount(keys % corpus.num_ngrams, minlength=corpus.num_ngrams)
    ref_len = np.log(float(corpus.num_items)) if corpus.num_items else 0.0
    weight = ref_len - np.log(np.maximum(1.0, document_frequency.astype(np.float64)))
    values = corpus.entry_count.astype(np.float64) * weight[corpus.entry_ngram]
    sentences = len(corpus.lengths)
    entry_sentence = np.repeat(np.arange(sentences), np.diff(corpus.entry_offsets))
    sq = np.bincount(entry_sentence * corpus.max_n + corpus.entry_order - 1,
                     weights=values**2, minlength=sentences * corpus.max_n)
    return values, np.sqrt(sq).reshape(sentences, corpus.max_n)


def sentence_cider_array(corpus: CorpusNgrams, sigma: float = 6.0) -> np.ndarray:
    """Per-sample CIDEr-D, ``[I]`` (pycocoevalcap's second return value)."""
    n = corpus.max_n
    values, norms = _tfidf(corpus)
    owner, entry = corpus.expand(corpus.hyp_sentence)
    hyp_keys = owner * corpus.num_ngrams + corpus.entry_ngram[entry]  # sorted: items, then ids
    hyp_values = values[entry]
    ref_owner, ref_entry = corpus.expand(corpus.ref_sentence)
    item = corpus.ref_item[ref_owner]
    keys = item * corpus.num_ngrams + corpus.entry_ngram[ref_entry]
    if len(hyp_keys):
        pos = np.minimum(np.searchsorted(hyp_keys, keys), len(hyp_keys) - 1)
        found = hyp_keys[pos] == keys
        vh = np.where(found, hyp_values[pos], 0.0)
    else:
        vh = np.zeros(len(keys))
    vr = values[ref_entry]
    refs = len(corpus.ref_sentence)
    val = np.bincount(ref_owner * n + corpus.entry_order[ref_entry] - 1,
                      weights=np.minimum(vh, vr) * vr, minlength=refs * n).reshape(refs, n)
    norm_h = norms[corpus.hyp_sentence[corpus.ref_item]]
    norm_r = norms[corpus.ref_sentence]
    both = (norm_h != 0) & (norm_r != 0)
    val = np.where(both, val / np.where(both, norm_h * norm_r, 1.0), val)
    bigrams = np.maximum(corpus.lengths - 1, 0).astype(np.float64)
    delta = bigrams[corpus.hyp_sentence[corpus.ref_item]] - bigrams[corpus.ref_sentence]
    val = val * (np.e ** (-(delta**2) / (2 * sigma**2)))[:, None]
    per_item = np.zeros((corpus.num_items, n))
    np.add.at(per_item, corpus.ref_item, val)
    num_refs = np.bincount(corpus.ref_item, minlength=corpus.num_items)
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
