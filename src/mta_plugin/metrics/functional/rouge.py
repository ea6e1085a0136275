"""ROUGE-L exactly as pycocoevalcap's ``Rouge`` (``beta = 1.2``, max precision and recall over refs).

Tokens are ``str.split(" ")`` as in pycocoevalcap (an empty caption is one empty token).
The longest common subsequence uses the bit-parallel recurrence of Allison and Dix
(1986): one pass over the hypothesis per reference instead of pycocoevalcap's O(n * m)
table, with the same integer result, run on uint64 lanes for all pairs at once
(references up to 63 tokens) and on Python integers for longer references.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mta_plugin.errors import MTAConfigError
from mta_plugin.metrics.functional._arrays import run_starts, sorted_unique
from mta_plugin.metrics.functional._inputs import caption_inputs
from mta_plugin.metrics.functional._ngrams import CorpusNgrams
from mta_plugin.metrics.functional._parallel import paused_gc, thread_run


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


def _popcount(values: np.ndarray) -> np.ndarray:
    if hasattr(np, "bitwise_count"):
        return np.bitwise_count(values).astype(np.int64)
    return np.array([int(v).bit_count() for v in values.tolist()], dtype=np.int64)


def _csr_tokens(sentences: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Token ids (from 1) of ``s.split(" ")`` for every sentence, as (ids, offsets)."""
    lengths = np.fromiter((s.count(" ") + 1 for s in sentences), dtype=np.int64, count=len(sentences))
    words = " ".join(sentences).split(" ")  # == the concatenation of every s.split(" ")
    vocab = {w: i for i, w in enumerate(dict.fromkeys(words), start=1)}
    ids = np.fromiter(map(vocab.__getitem__, words), dtype=np.int64, count=len(words))
    return ids, np.r_[0, np.cumsum(lengths)]


LCS_CHUNK = 1 << 14
"""(hypothesis, reference) pairs run through the bit-parallel recurrence at once."""


def _lcs_vectorised(ids: np.ndarray, offsets: np.ndarray, pair_hyp: np.ndarray, pair_ref: np.ndarray,
                    threads: int = 1) -> np.ndarray:
    """LCS of many (hypothesis, reference of <= 63 tokens) pairs: the recurrence on uint64 lanes.

    Pairs are taken in reference order, so each chunk looks its tokens up in a narrow,
    cache-resident window of the (reference, token) -> position-mask table.
    """
    lengths = np.diff(offsets)
    refs = sorted_unique(pair_ref)
    owner = np.repeat(refs, lengths[refs])
    first = np.repeat(offsets[refs], lengths[refs])
    position = np.arange(len(owner)) - np.repeat(np.cumsum(lengths[refs]) - lengths[refs], lengths[refs])
    vocab = int(ids.max()) + 1 if len(ids) else 1
    packed = np.sort((owner * vocab + ids[first + position]) * 64 + position)
    keys, bits = packed >> 6, np.left_shift(np.uint64(1), (packed & 63).astype(np.uint64))
    starts = run_starts(keys)
    table_keys = keys[starts]
    table_masks = np.bitwise_or.reduceat(bits, starts) if len(keys) else bits
    out = np.zeros(len(pair_hyp), dtype=np.int64)
    one = np.uint64(1)
    by_ref = np.argsort(pair_ref, kind="stable")
    chunk = LCS_CHUNK

    def lcs_chunk(start: int) -> None:
        sel = by_ref[start:start + chunk]
        h, r = pair_hyp[sel], pair_ref[sel]
        lo, hi = np.searchsorted(table_keys, (int(r[0]) * vocab, (int(r[-1]) + 1) * vocab))
        window_keys, window_masks = table_keys[lo:hi], table_masks[lo:hi]
        width = int(lengths[h].max()) if len(h) else 0
        rows = np.repeat(np.arange(len(h)), lengths[h])
        cols = np.arange(len(rows)) - np.repeat(np.cumsum(lengths[h]) - lengths[h], lengths[h])
        query = np.full((len(h), width), -1, dtype=np.int64)  # -1: padding, never in the table
        query[rows, cols] = r[rows] * vocab + ids[offsets[h][rows] + cols]
        pos = np.minimum(np.searchsorted(window_keys, query), max(len(window_keys) - 1, 0))
        masks = (np.where(window_keys[pos] == query, window_masks[pos], np.uint64(0)) if len(window_keys)
                 else np.zeros(query.shape, dtype=np.uint64))
        lanes = np.zeros(len(h), dtype=np.uint64)
        for t in range(width):
            x = lanes | masks[:, t]
            lanes = x & ((x - ((lanes << one) | one)) ^ x)
        out[sel] = _popcount(lanes)

    thread_run(lcs_chunk, range(0, len(pair_hyp), chunk), threads)
    return out


def sentence_rouge_array(hyps: list[str], refs: list[list[str]], beta: float = 1.2, threads: int = 1) -> np.ndarray:
    """Per-sample ROUGE-L on tokenized captions, ``[N]`` (``threads`` for the LCS pass; same values)."""
    with paused_gc():
        return _sentence_rouge_array(hyps, refs, beta, threads)


def _sentence_rouge_array(hyps: list[str], refs: list[list[str]], beta: float, threads: int) -> np.ndarray:
    index: dict[str, int] = {}
    hyp_id = np.fromiter((index.setdefault(h, len(index)) for h in hyps), dtype=np.int64, count=len(hyps))
    counts = np.fromiter(map(len, refs), dtype=np.int64, count=len(refs))
    pair_item = np.repeat(np.arange(len(refs), dtype=np.int64), counts)
    pair_ref = np.fromiter((index.setdefault(r, len(index)) for rs in refs for r in rs), dtype=np.int64,
                           count=int(counts.sum()))
    distinct = list(index)
    ids, offsets = _csr_tokens(distinct)
    return _rouge_of_pairs(distinct, ids, offsets, hyp_id[pair_item], pair_ref, counts, beta, threads)


def _rouge_of_pairs(sentences: list[str], ids: np.ndarray, offsets: np.ndarray, pair_hyp: np.ndarray,
                    pair_ref: np.ndarray, counts: np.ndarray, beta: float, threads: int) -> np.ndarray:
    """ROUGE-L per item from its (hypothesis, reference) pairs, item-major (``counts`` pairs per item)."""
    lengths = np.diff(offsets)
    lcs = np.zeros(len(pair_hyp), dtype=np.int64)
    short = lengths[pair_ref] <= 63
    if short.any():
        lcs[short] = _lcs_vectorised(ids, offsets, pair_hyp[short], pair_ref[short], threads=threads)
    for k in np.flatnonzero(~short).tolist():  # long references: Python integers as bit vectors
        lcs[k] = lcs_length(sentences[pair_hyp[k]].split(" "), _match_masks(sentences[pair_ref[k]].split(" ")))
    prec = lcs / lengths[pair_hyp].astype(np.float64)
    rec = lcs / lengths[pair_ref].astype(np.float64)
    scores = np.zeros(len(counts), dtype=np.float64)
    if len(pair_hyp):
        first = np.r_[0, np.cumsum(counts)[:-1]]
        prec_max = np.maximum.reduceat(prec, first)
        rec_max = np.maximum.reduceat(rec, first)
        ok = (prec_max != 0) & (rec_max != 0)
        beta2 = beta**2
        scores[ok] = ((1 + beta2) * prec_max[ok] * rec_max[ok]) / (rec_max[ok] + beta2 * prec_max[ok])
    return scores


def corpus_rouge_array(corpus: CorpusNgrams, beta: float = 1.2) -> np.ndarray:
    """Per-item ROUGE-L of a :class:`CorpusNgrams`, reusing its token ids (``[I]``).

    pycocoevalcap splits on single spaces, so an empty caption is one empty token; when
    some sentence would split differently on ``" "`` than on whitespace (tabs, runs of
    spaces), the captions are re-read from their strings instead. Same values either way.
    """
    with paused_gc():
        counts = np.diff(corpus.refset_offsets)[corpus.item_refset]
        item, _, pair_ref = corpus.item_refs()
        pair_hyp = corpus.hyp_sentence[item]
        if not corpus.space_split:
            ids, offsets = _csr_tokens(corpus.sentences)
        else:
            ids, offsets = _with_empty_tokens(corpus.token_ids, corpus.lengths)
        return _rouge_of_pairs(corpus.sentences, ids, offsets, pair_hyp, pair_ref, counts, float(beta),
                               corpus.threads)


def _with_empty_tokens(ids: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``str.split()`` token ids turned into ``split(" ")`` ones: an empty sentence gets one empty token."""
    empty = lengths == 0
    sizes = np.where(empty, 1, lengths)
    offsets = np.zeros(len(lengths) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    if not empty.any():
        return ids, offsets
    out = np.empty(int(offsets[-1]), dtype=ids.dtype)
    out[offsets[:-1][empty]] = int(ids.max(initial=0)) + 1  # the empty word, in no other sentence
    keep = np.ones(len(out), dtype=bool)
    keep[offsets[:-1][empty]] = False
    out[keep] = ids
    return out, offsets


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
