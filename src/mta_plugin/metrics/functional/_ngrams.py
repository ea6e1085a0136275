"""Vectorised n-gram statistics shared by BLEU and CIDEr-D.

Captions are deduplicated, split on whitespace (``str.split()``, as pycocoevalcap's
``precook``), mapped to integer token ids and their 1..n-grams packed into integers.
Items that share the same list of references (every prediction matched to one
ground-truth object) share one *reference set*, so clipping counts and document
frequencies are computed once per set. Counting uses sorts of int64 keys, never a
Python dict per caption.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mta_plugin.metrics.functional._arrays import expand_ranges, run_starts, sorted_unique

_ORDER_SHIFT = 58  # large vocabularies: the n-gram order lives in the top bits of the key


@dataclass(frozen=True)
class RefsetTable:
    """Entries of every reference set, sorted by ``key = refset * num_ngrams + ngram``.

    Attributes:
        keys: ``[K]`` distinct keys (sorted).
        row_start: ``[K + 1]`` first row of each key in the row arrays.
        max_count: ``[K]`` highest count of the n-gram among the set's references (BLEU clipping).
        row_ref: ``[W]`` position of the reference inside its set.
        row_count: ``[W]`` count of the n-gram in that reference.
    """

    keys: np.ndarray
    row_start: np.ndarray
    max_count: np.ndarray
    row_ref: np.ndarray
    row_count: np.ndarray


@dataclass(frozen=True)
class CorpusNgrams:
    """Sparse n-gram counts of a caption corpus: one hypothesis and >= 1 references per item.

    Attributes:
        num_items: number of (hypothesis, references) items.
        max_n: highest n-gram order counted.
        hyp_sentence: ``[I]`` index of each item's hypothesis among the distinct sentences.
        item_refset: ``[I]`` reference set of each item.
        refset_offsets: ``[S + 1]`` CSR offsets into ``refset_sentences``.
        refset_sentences: the distinct-sentence index of each reference of each set, in order.
        refset_items: ``[S]`` number of items that use each reference set.
        lengths: ``[U]`` token count of each distinct sentence.
        entry_offsets: ``[U + 1]`` CSR offsets of each distinct sentence's n-gram entries.
        entry_ngram: ``[E]`` n-gram id of each entry (sorted within a sentence).
        entry_count: ``[E]`` occurrences of that n-gram in that sentence.
        ngram_order: ``[G]`` order (1..max_n) of each n-gram id.
    """

    num_items: int
    max_n: int
    hyp_sentence: np.ndarray
    item_refset: np.ndarray
    refset_offsets: np.ndarray
    refset_sentences: np.ndarray
    refset_items: np.ndarray
    lengths: np.ndarray
    entry_offsets: np.ndarray
    entry_ngram: np.ndarray
    entry_count: np.ndarray
    ngram_order: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def num_ngrams(self) -> int:
        """Number of distinct n-grams (at least 1, so it can scale keys)."""
        return max(len(self.ngram_order), 1)

    @property
    def entry_order(self) -> np.ndarray:
        """``[E]`` n-gram order of each entry."""
        return self.ngram_order[self.entry_ngram] if len(self.entry_ngram) else np.zeros(0, np.int64)

    def expand(self, sentences: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Entries of a list of (possibly repeated) sentences.

        Args:
            sentences: ``[K]`` distinct-sentence indices.

        Returns:
            ``(owner, entry)``: for every entry of every listed sentence, the position in
            ``sentences`` it belongs to and its entry index.
        """
        return expand_ranges(self.entry_offsets[sentences], self.entry_offsets[sentences + 1])

    def item_refs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per (item, reference): ``(item, position in its set, distinct-sentence index)``."""
        starts = self.refset_offsets[self.item_refset]
        item, row = expand_ranges(starts, self.refset_offsets[self.item_refset + 1])
        return item, row - starts[item], self.refset_sentences[row]

    def refset_table(self) -> RefsetTable:
        """The (cached) :class:`RefsetTable` of this corpus."""
        if "refset" not in self._cache:
            self._cache["refset"] = self._build_refset_table()
        return self._cache["refset"]

    def _build_refset_table(self) -> RefsetTable:
        sets = np.repeat(np.arange(len(self.refset_items), dtype=np.int64), np.diff(self.refset_offsets))
        position = np.arange(len(self.refset_sentences)) - self.refset_offsets[sets]
        owner, entry = self.expand(self.refset_sentences)
        keys = sets[owner] * self.num_ngrams + self.entry_ngram[entry]
        refs_per_set = int(np.diff(self.refset_offsets).max()) if len(self.refset_items) else 1
        order = np.argsort(keys * refs_per_set + position[owner])
        keys, row_ref, row_count = keys[order], position[owner][order], self.entry_count[entry][order]
        starts = run_starts(keys)
        max_count = np.maximum.reduceat(row_count, starts) if len(keys) else np.zeros(0, np.int64)
        return RefsetTable(keys[starts], np.r_[starts, len(keys)], max_count, row_ref, row_count)

    def document_frequency(self) -> np.ndarray:
        """``[G]`` number of items whose references contain each n-gram (CIDEr's DF)."""
        table = self.refset_table()
        weights = self.refset_items[table.keys // self.num_ngrams].astype(np.float64)
        return np.bincount(table.keys % self.num_ngrams, weights=weights, minlength=self.num_ngrams)

    def hyp_matches(self, chunk: int = 1 << 16):
        """Join every hypothesis entry with its item's reference set, in chunks of items.

        Yields:
            ``(item, entry, pos, found)`` arrays: for each entry of each hypothesis, its
            item, entry index, the index of its key in :attr:`RefsetTable.keys` and
            whether the reference set has that n-gram at all.
        """
        table = self.refset_table()
        for start in range(0, self.num_items, chunk):
            items = np.arange(start, min(start + chunk, self.num_items))
            owner, entry = self.expand(self.hyp_sentence[items])
            item = items[owner]
            keys = self.item_refset[item] * self.num_ngrams + self.entry_ngram[entry]
            pos = np.minimum(np.searchsorted(table.keys, keys), max(len(table.keys) - 1, 0))
            found = table.keys[pos] == keys if len(table.keys) else np.zeros(len(keys), dtype=bool)
            yield item, entry, pos, found


def _token_ids(sentences: list[str]) -> tuple[np.ndarray, np.ndarray, int]:
    lengths = np.fromiter(map(len, map(str.split, sentences)), dtype=np.int64, count=len(sentences))
    words = " ".join(sentences).split()  # same words as splitting each sentence
    # ids start at 1 so that 0 never appears inside a packed n-gram
    vocab = {w: i for i, w in enumerate(dict.fromkeys(words), start=1)}
    ids = np.fromiter(map(vocab.__getitem__, words), dtype=np.int64, count=len(words))
    return ids, lengths, len(vocab)


def _packed_ngrams(tokens: np.ndarray, lengths: np.ndarray, max_n: int, vocab: int):
    """Exact integer keys of all 1..max_n-grams (no hashing), and the sentence of each."""
    sentence_of = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    remaining = np.cumsum(lengths)[sentence_of] - np.arange(len(tokens), dtype=np.int64)
    base = vocab + 1
    packable = float(base) ** max_n < 2.0**62
    keys_all, sent_all = [], []
    key = np.zeros(len(tokens), dtype=np.int64)
    shifted = np.zeros(len(tokens), dtype=np.int64)
    for k in range(1, max_n + 1):
        valid = remaining >= k
        shifted[: max(len(tokens) - k + 1, 0)] = tokens[k - 1:]
        shifted[max(len(tokens) - k + 1, 0):] = 0
        if packable:
            key = key * base + shifted
            keys_all.append(key[valid])
        else:
            # large vocabulary: re-index (previous n-gram id, next token) densely at each order
            pair = key * base + shifted
            uniq = sorted_unique(pair)
            key = np.searchsorted(uniq, pair).astype(np.int64) + 1
            keys_all.append(key[valid] + (k << _ORDER_SHIFT))
        sent_all.append(sentence_of[valid])
    keys = np.concatenate(keys_all) if keys_all else np.zeros(0, np.int64)
    sentences = np.concatenate(sent_all) if sent_all else np.zeros(0, np.int64)
    if packable:
        bounds = base ** np.arange(1, max_n, dtype=np.int64)
        order_of = lambda u: np.searchsorted(bounds, u, side="right") + 1  # noqa: E731
    else:
        order_of = lambda u: u >> _ORDER_SHIFT  # noqa: E731
    return keys, sentences, order_of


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
    refsets: dict[tuple[int, ...], int] = {}
    item_refset = np.fromiter(
        (refsets.setdefault(tuple(index.setdefault(s, len(index)) for s in r), len(refsets)) for r in references),
        dtype=np.int64, count=len(references))
    set_sizes = np.fromiter(map(len, refsets), dtype=np.int64, count=len(refsets))
    refset_offsets = np.zeros(len(refsets) + 1, dtype=np.int64)
    np.cumsum(set_sizes, out=refset_offsets[1:])
    refset_sentences = np.fromiter((s for r in refsets for s in r), dtype=np.int64, count=int(set_sizes.sum()))
    tokens, lengths, vocab = _token_ids(list(index))
    keys, sentence, order_of = _packed_ngrams(tokens, lengths, max_n, vocab)
    uniq = sorted_unique(keys)
    num = max(len(uniq), 1)
    pairs = np.sort(sentence * num + np.searchsorted(uniq, keys))
    starts = run_starts(pairs)
    distinct = pairs[starts]
    counts = np.diff(np.r_[starts, len(pairs)])
    offsets = np.zeros(len(index) + 1, dtype=np.int64)
    np.cumsum(np.bincount(distinct // num, minlength=len(index)), out=offsets[1:])
    return CorpusNgrams(
        num_items=len(hypotheses),
        max_n=max_n,
        hyp_sentence=hyp_sentence,
        item_refset=item_refset,
        refset_offsets=refset_offsets,
        refset_sentences=refset_sentences,
        refset_items=np.bincount(item_refset, minlength=len(refsets)),
        lengths=lengths,
        entry_offsets=offsets,
        entry_ngram=(distinct % num).astype(np.int64),
        entry_count=counts.astype(np.int64),
        ngram_order=np.asarray(order_of(uniq), dtype=np.int64),
    )
