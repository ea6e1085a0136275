"""Vectorised n-gram statistics shared by BLEU and CIDEr-D.

Captions are deduplicated, split on whitespace (``str.split()``, as pycocoevalcap's
``precook``), mapped to integer token ids and their 1..n-grams packed into integers, so
that counting, clipping and document frequencies are a handful of numpy sorts instead
of one Python dict per caption.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CorpusNgrams:
    """Sparse n-gram counts of a caption corpus: one hypothesis and >= 1 references per item.

    Attributes:
        num_items: number of (hypothesis, references) items.
        max_n: highest n-gram order counted.
        hyp_sentence: ``[I]`` index of each item's hypothesis among the distinct sentences.
        ref_item: ``[R]`` item of each reference, items in order.
        ref_sentence: ``[R]`` index of each reference among the distinct sentences.
        lengths: ``[U]`` token count of each distinct sentence.
        entry_offsets: ``[U + 1]`` CSR offsets of each distinct sentence's n-gram entries.
        entry_ngram: ``[E]`` dense n-gram id of each entry (ids shared across sentences).
        entry_order: ``[E]`` n-gram order (1..max_n) of each entry.
        entry_count: ``[E]`` occurrences of that n-gram in that sentence.
        num_ngrams: number of distinct n-grams.
    """

    num_items: int
    max_n: int
    hyp_sentence: np.ndarray
    ref_item: np.ndarray
    ref_sentence: np.ndarray
    lengths: np.ndarray
    entry_offsets: np.ndarray
    entry_ngram: np.ndarray
    entry_order: np.ndarray
    entry_count: np.ndarray
    num_ngrams: int

    def expand(self, sentences: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Entries of a list of (possibly repeated) sentences.

        Args:
            sentences: ``[K]`` distinct-sentence indices.

        Returns:
            ``(owner, entry)``: for every entry of every listed sentence, the position in
            ``sentences`` it belongs to and its entry index.
        """
        starts = self.entry_offsets[sentences]
        sizes = self.entry_offsets[sentences + 1] - starts
        owner = np.repeat(np.arange(len(sentences), dtype=np.int64), sizes)
        first = np.cumsum(sizes) - sizes
        entry = np.arange(int(sizes.sum()), dtype=np.int64) - np.repeat(first - starts, sizes)
        return owner, entry

    def ref_item_ngrams(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distinct (item, n-gram) pairs over each item's references, with the max count.

        Returns:
            ``(keys, max_count, order)`` sorted by ``keys = item * num_ngrams + ngram``:
            ``max_count`` is the highest count of the n-gram in one of the item's
            references (BLEU's clipping count), ``order`` its n-gram order.
        """
        owner, entry = self.expand(self.ref_sentence)
        keys = self.ref_item[owner] * self.num_ngrams + self.entry_ngram[entry]
        counts = self.entry_count[entry]
        order = np.lexsort((counts, keys))
        keys, counts, entry = keys[order], counts[order], entry[order]
        last = np.ones(len(keys), dtype=bool)
        last[:-1] = keys[1:] != keys[:-1]
        return keys[last], counts[last], self.entry_order[entry[last]]


def _token_ids(sentences: list[str]) -> tuple[np.ndarray, np.ndarray, int]:
    vocab: dict[str, int] = {}
    ids: list[int] = []
    lengths = np.empty(len(sentences), dtype=np.int64)
    for i, sentence in enumerate(sentences):
        words = sentence.split()
        lengths[i] = len(words)
        # ids start at 1 so that 0 never appears inside a packed n-gram
        ids.extend(vocab.setdefault(w, len(vocab) + 1) for w in words)
    return np.asarray(ids, dtype=np.int64), lengths, len(vocab)


def _packed_ngrams(tokens: np.ndarray, lengths: np.ndarray, max_n: int, vocab: int):
    """Integer keys of all 1..max_n-grams, their sentence and order; exact (no hashing)."""
    sentence_of = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    pos_in = np.arange(len(tokens), dtype=np.int64) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    remaining = np.repeat(lengths, lengths) - pos_in  # tokens left in the sentence from here
    base = vocab + 1
    packable = float(base) ** max_n < 2.0**62
    keys_all, sent_all, order_all = [], [], []
    key = np.zeros(len(tokens), dtype=np.int64)
    prev_ids = None
    for k in range(1, max_n + 1):
        valid = remaining >= k
        shifted = np.zeros(len(tokens), dtype=np.int64)
        if k <= len(tokens):
            shifted[: len(tokens) - k + 1] = tokens[k - 1:]
        if packable:
            key = key * base + shifted
            k_keys = key[valid]
        else:
            # Large vocabulary: re-index (previous n-gram id, next token) pairs densely.
            pair = (prev_ids if prev_ids is not None else np.zeros(len(tokens), np.int64))
            pair = pair * base + shifted
            uniq, inverse = np.unique(pair, return_inverse=True)
            prev_ids = inverse.astype(np.int64) + 1
            k_keys = prev_ids[valid] + (k << 58)
            del uniq
        keys_all.append(k_keys)
        sent_all.append(sentence_of[valid])
        order_all.append(np.full(int(valid.sum()), k, dtype=np.int64))
    return np.concatenate(keys_all), np.concatenate(sent_all), np.concatenate(order_all)


def corpus_ngrams(hypotheses: list[str], references: list[list[str]], max_n: int = 4) -> CorpusNgrams:
    """Count the n-grams of a corpus once, for BLEU and CIDEr-D.

    Args:
        hypotheses: one (tokenized) hypothesis per item.
        references: the (tokenized) references of each item.
        max_n: highest n-gram order.

    Returns:
        The sparse counts as a :class:`CorpusNgrams`.
    """
    index: dict[str, int] = {}
    hyp_sentence = np.fromiter((index.setdefault(h, len(index)) for h in hypotheses),
                               dtype=np.int64, count=len(hypotheses))
    ref_counts = np.fromiter((len(r) for r in references), dtype=np.int64, count=len(references))
    ref_item = np.repeat(np.arange(len(references), dtype=np.int64), ref_counts)
    ref_sentence = np.fromiter((index.setdefault(s, len(index)) for r in references for s in r),
                               dtype=np.int64, count=int(ref_counts.sum()))
    distinct = list(index)
    tokens, lengths, vocab = _token_ids(distinct)
    keys, sentence, order = _packed_ngrams(tokens, lengths, max_n, vocab)
    uniq, ngram_id = np.unique(keys, return_inverse=True)
    pair = sentence * len(uniq) + ngram_id
    pair_uniq, first, counts = np.unique(pair, return_index=True, return_counts=True)
    entry_sentence = pair_uniq // max(len(uniq), 1)
    offsets = np.zeros(len(distinct) + 1, dtype=np.int64)
    np.cumsum(np.bincount(entry_sentence, minlength=len(distinct)), out=offsets[1:])
    return CorpusNgrams(
        num_items=len(hypotheses),
        max_n=max_n,
        hyp_sentence=hyp_sentence,
        ref_item=ref_item,
        ref_sentence=ref_sentence,
        lengths=lengths,
        entry_offsets=offsets,
        entry_ngram=(pair_uniq % max(len(uniq), 1)).astype(np.int64),
        entry_order=order[first],
        entry_count=counts.astype(np.int64),
        num_ngrams=max(len(uniq), 1),
    )
