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
from itertools import chain

import numpy as np

from mta_plugin.metrics.functional._arrays import expand_ranges, run_starts, sorted_unique
from mta_plugin.metrics.functional._parallel import paused_gc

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

    def order_of(self, ngram_ids: np.ndarray) -> np.ndarray:
        """Order (1..max_n) of n-gram ids, without a gather: ids are sorted by order.

        Keys of order ``k`` sort before those of order ``k + 1`` (both key layouts), so the
        ids of one order form one range and a few comparisons give the order.
        """
        if "order_starts" not in self._cache:
            self._cache["order_starts"] = np.searchsorted(self.ngram_order, np.arange(2, self.max_n + 1))
        order = np.ones(len(ngram_ids), dtype=np.int64)
        for start in self._cache["order_starts"].tolist():
            order += ngram_ids >= start
        return order

    @property
    def entry_order(self) -> np.ndarray:
        """``[E]`` n-gram order of each entry."""
        return self.order_of(self.entry_ngram)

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

    def cider_weights(self) -> np.ndarray:
        """``[G]`` CIDEr-D's ``log(items) - log(max(1, df))`` per n-gram (cached)."""
        if "weights" not in self._cache:
            ref_len = np.log(float(self.num_items)) if self.num_items else 0.0
            self._cache["weights"] = ref_len - np.log(np.maximum(1.0, self.document_frequency()))
        return self._cache["weights"]

    def sentence_norms(self) -> np.ndarray:
        """``[U, max_n]`` L2 norm of each distinct sentence's TF-IDF vector per order (cached)."""
        if "norms" not in self._cache:
            weight = self.cider_weights()
            values = self.entry_count * weight[self.entry_ngram]
            sentence = np.repeat(np.arange(len(self.lengths)), np.diff(self.entry_offsets))
            sq = np.bincount(sentence * self.max_n + self.entry_order - 1, weights=values * values,
                             minlength=len(self.lengths) * self.max_n)
            self._cache["norms"] = np.sqrt(sq).reshape(len(self.lengths), self.max_n)
        return self._cache["norms"]

    def match_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """One pass over all hypothesis n-grams for BLEU and CIDEr-D (cached).

        Returns:
            ``(clipped [I, max_n], dots [I, W, max_n])``: BLEU's clipped match count per
            order, and CIDEr-D's ``sum min(h, r) * r`` per (item, reference position, order),
            ``W`` being the largest number of references of an item.
        """
        if "match" in self._cache:
            return self._cache["match"]
        n, items = self.max_n, self.num_items
        table, weight = self.refset_table(), self.cider_weights()
        width = int(np.diff(self.refset_offsets).max()) if len(self.refset_items) else 1
        clipped, dots = np.zeros(items * n), np.zeros(items * width * n)
        for item, entry, pos, found in self.hyp_matches():
            item, entry, pos = item[found], entry[found], pos[found]
            gid = self.entry_ngram[entry]
            order = self.order_of(gid)
            count = self.entry_count[entry]
            clipped += np.bincount(item * n + order - 1, weights=np.minimum(count, table.max_count[pos]),
                                   minlength=len(clipped))
            k, row = expand_ranges(table.row_start[pos], table.row_start[pos + 1])
            w = weight[gid[k]]
            vh, vr = count[k] * w, table.row_count[row] * w  # pycocoevalcap: float(tf) * (ref_len - df)
            dots += np.bincount((item[k] * width + table.row_ref[row]) * n + order[k] - 1,
                                weights=np.minimum(vh, vr) * vr, minlength=len(dots))
        self._cache["match"] = (clipped.reshape(items, n), dots.reshape(items, width, n))
        return self._cache["match"]

    def hyp_matches(self, chunk: int = 1 << 14):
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


def _token_positions(lengths: np.ndarray, num_tokens: int) -> tuple[np.ndarray, np.ndarray]:
    """The sentence of every token and how many tokens its sentence has from it on (itself included)."""
    sentence_of = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    remaining = np.cumsum(lengths)[sentence_of] - np.arange(num_tokens, dtype=np.int64)
    return sentence_of, remaining


def _chunk_keys(tokens: np.ndarray, lengths: np.ndarray, max_n: int, base: int) -> tuple[np.ndarray, np.ndarray]:
    """Packed keys ``t1 * base^(k-1) + ... + tk`` of all 1..max_n-grams of some sentences.

    Keys of order ``k`` lie in ``[base^(k-1), base^k)``, so orders never collide.
    """
    sentence_of, remaining = _token_positions(lengths, len(tokens))
    keys_all, sent_all = [], []
    key = np.zeros(len(tokens), dtype=np.int64)
    for k in range(1, max_n + 1):
        valid = remaining >= k
        m = max(len(tokens) - k + 1, 0)
        key[:m] = key[:m] * base + tokens[k - 1:k - 1 + m]
        keys_all.append(key[valid])
        sent_all.append(sentence_of[valid])
    return np.concatenate(keys_all), np.concatenate(sent_all)


def _dense_keys(tokens: np.ndarray, lengths: np.ndarray, max_n: int, base: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact n-gram keys for vocabularies too large to pack ``max_n`` ids in 62 bits.

    Every order re-indexes (previous n-gram id, next token) densely; the order sits in the
    top bits.
    """
    sentence_of, remaining = _token_positions(lengths, len(tokens))
    keys_all, sent_all = [], []
    key = np.zeros(len(tokens), dtype=np.int64)
    for k in range(1, max_n + 1):
        valid = remaining >= k
        shifted = np.zeros(len(tokens), dtype=np.int64)
        m = max(len(tokens) - k + 1, 0)
        shifted[:m] = tokens[k - 1:k - 1 + m]
        pair = key * base + shifted
        key = np.searchsorted(sorted_unique(pair), pair).astype(np.int64) + 1
        keys_all.append(key[valid] + (k << _ORDER_SHIFT))
        sent_all.append(sentence_of[valid])
    return np.concatenate(keys_all), np.concatenate(sent_all)


def _sentence_chunks(lengths: np.ndarray, tokens_per_chunk: int) -> list[tuple[int, int]]:
    """Consecutive sentence ranges of about ``tokens_per_chunk`` tokens (cache-sized work)."""
    ends = np.cumsum(lengths)
    bounds = [0]
    while bounds[-1] < len(lengths):
        done = int(ends[bounds[-1] - 1]) if bounds[-1] else 0
        bounds.append(max(int(np.searchsorted(ends, done + tokens_per_chunk, side="right")), bounds[-1] + 1))
    return list(zip(bounds[:-1], bounds[1:]))


def _count_ngrams(tokens: np.ndarray, lengths: np.ndarray, max_n: int, vocab: int,
                  tokens_per_chunk: int = 1 << 17):
    """Per-sentence n-gram counts: ``(entry_sentence, entry_ngram, entry_count, ngram_order)``.

    Works on cache-sized chunks of sentences and writes into preallocated outputs: large
    fresh temporaries cost more in page faults than in arithmetic.
    """
    base = vocab + 1
    offsets = np.r_[0, np.cumsum(lengths)]
    if float(base) ** max_n < 2.0**62:
        chunks = _sentence_chunks(lengths, tokens_per_chunk)

        def keys_of(lo: int, hi: int):
            return _chunk_keys(tokens[offsets[lo]:offsets[hi]], lengths[lo:hi], max_n, base)

        bounds = base ** np.arange(1, max_n, dtype=np.int64)
        order_of = lambda u: np.searchsorted(bounds, u, side="right") + 1  # noqa: E731
    else:
        chunks = [(0, len(lengths))]
        whole = _dense_keys(tokens, lengths, max_n, base)

        def keys_of(lo: int, hi: int):
            return whole

        order_of = lambda u: u >> _ORDER_SHIFT  # noqa: E731
    positions = int(np.maximum(lengths[:, None] - np.arange(max_n)[None, :], 0).sum()) if len(lengths) else 0
    sentence = np.empty(positions, dtype=np.int32)
    ngram = np.empty(positions, dtype=np.int32)
    count = np.empty(positions, dtype=np.int32)
    local_universe, spans, filled = [], [], 0
    for lo, hi in chunks:
        keys, local = keys_of(lo, hi)
        universe = sorted_unique(keys)  # this chunk's n-grams; ids are remapped to global ones below
        num = max(len(universe), 1)
        pairs = np.sort(local * num + np.searchsorted(universe, keys))
        starts = run_starts(pairs)
        end = filled + len(starts)
        distinct = pairs[starts]
        sentence[filled:end] = distinct // num + lo
        ngram[filled:end] = distinct % num
        count[filled:end] = np.diff(np.append(starts, len(pairs)))
        local_universe.append(universe)
        spans.append((filled, end))
        filled = end
    uniq = sorted_unique(np.concatenate(local_universe)) if local_universe else np.zeros(0, np.int64)
    for universe, (start, end) in zip(local_universe, spans):
        ngram[start:end] = np.searchsorted(uniq, universe).astype(np.int32)[ngram[start:end]]
    return sentence[:filled], ngram[:filled], count[:filled], np.asarray(order_of(uniq), dtype=np.int64)


def corpus_ngrams(hypotheses: list[str], references: list[list[str]], max_n: int = 4) -> CorpusNgrams:
    """Count the n-grams of a corpus once, for BLEU and CIDEr-D.

    Args:
        hypotheses: one (tokenized) hypothesis per item.
        references: the (tokenized) references of each item.
        max_n: highest n-gram order.

    Returns:
        The sparse counts as a :class:`CorpusNgrams`.
    """
    with paused_gc():
        return _corpus_ngrams(hypotheses, references, max_n)


def _corpus_ngrams(hypotheses: list[str], references: list[list[str]], max_n: int) -> CorpusNgrams:
    keys = list(map(tuple, references))
    refsets = {r: i for i, r in enumerate(dict.fromkeys(keys))}
    item_refset = np.fromiter(map(refsets.__getitem__, keys), dtype=np.int64, count=len(keys))
    set_sizes = np.fromiter(map(len, refsets), dtype=np.int64, count=len(refsets))
    refset_offsets = np.zeros(len(refsets) + 1, dtype=np.int64)
    np.cumsum(set_sizes, out=refset_offsets[1:])
    index = {s: i for i, s in enumerate(dict.fromkeys(chain(hypotheses, chain.from_iterable(refsets))))}
    hyp_sentence = np.fromiter(map(index.__getitem__, hypotheses), dtype=np.int64, count=len(hypotheses))
    refset_sentences = np.fromiter(map(index.__getitem__, chain.from_iterable(refsets)), dtype=np.int64,
                                   count=int(set_sizes.sum()))
    tokens, lengths, vocab = _token_ids(list(index))
    sentence, ngram, count, ngram_order = _count_ngrams(tokens, lengths, max_n, vocab)
    offsets = np.zeros(len(index) + 1, dtype=np.int64)
    np.cumsum(np.bincount(sentence, minlength=len(index)), out=offsets[1:])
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
        entry_ngram=ngram,
        entry_count=count,
        ngram_order=ngram_order,
    )
