"""Vectorised n-gram statistics shared by BLEU and CIDEr-D.

Captions are deduplicated, split on whitespace (``str.split()``, as pycocoevalcap's
``precook``), mapped to integer token ids, and every 1..n-gram gets a dense id, order by
order (an n-gram is its (n-1)-gram's id and one more token), so ids sort as the token
sequences do and order ``k`` ids come before order ``k + 1``. Items that share the same
list of references (every prediction matched to one ground-truth object) share one
*reference set*, so clipping counts and document frequencies are computed once per set.

Every pass over the n-gram entries runs on cache-sized chunks (about
:data:`ENTRY_CHUNK` entries) and writes into preallocated arrays: on a TOD3Cap-val
corpus (39 M entries) fresh full-size temporaries cost more in page faults than the
arithmetic. Lookups of hypothesis n-grams in their reference sets go through the items
sorted by reference set, so each chunk searches a small, cache-resident slice of the
table. Counting uses sorts of int64 keys, never a Python dict per caption.
"""

from __future__ import annotations

import itertools
from collections import defaultdict
from dataclasses import dataclass, field
from itertools import chain, repeat

import numpy as np

from mta_plugin.metrics.functional._arrays import expand_ranges, run_starts
from mta_plugin.metrics.functional._parallel import paused_gc, thread_map, thread_run

ENTRY_CHUNK = 1 << 18
"""Entries (or token positions) handled per chunk by the passes over all n-grams."""

MATCH_CHUNK = 1 << 16
"""Hypothesis entries looked up per chunk (their table window then stays in the CPU cache)."""

_DENSE_TABLE_LIMIT = 1 << 24
"""Largest (previous id x vocabulary) space relabelled with a lookup table instead of a sort."""


@dataclass(frozen=True)
class RefsetTable:
    """Entries of every reference set, sorted by ``key = refset * num_ngrams + ngram``.

    Attributes:
        keys: ``[K]`` distinct keys (sorted).
        row_start: ``[K + 1]`` first row of each key in the row arrays.
        max_count: ``[K]`` highest count of the n-gram among the set's references (BLEU clipping).
        row_ref: ``[W]`` position of the reference inside its set.
        row_count: ``[W]`` count of the n-gram in that reference.
        set_start: ``[S + 1]`` first key of each reference set (its slice of ``keys``).
    """

    keys: np.ndarray
    row_start: np.ndarray
    max_count: np.ndarray
    row_ref: np.ndarray
    row_count: np.ndarray
    set_start: np.ndarray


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
        sentences: the ``U`` distinct sentences (hypotheses first, then references).
        token_ids: ``[T]`` token id (from 1) of every ``str.split()`` token of every distinct sentence.
        space_split: whether every non-empty sentence has the same tokens under ``split(" ")``
            (pycocoevalcap's ROUGE-L) as under ``split()``, so ROUGE-L can reuse ``token_ids``.
        threads: threads for the chunked passes (same values with any number).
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
    sentences: list = field(default_factory=list, repr=False)
    token_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32), repr=False)
    space_split: bool = False
    threads: int = 1
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def num_ngrams(self) -> int:
        """Number of distinct n-grams (at least 1, so it can scale keys)."""
        return max(len(self.ngram_order), 1)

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
        """The table, built over chunks of reference sets (keys are set-major, so chunks concatenate)."""
        g = self.num_ngrams
        num_sets = len(self.refset_items)
        set_sizes = np.diff(self.refset_offsets)
        ref_entries = np.diff(self.entry_offsets)[self.refset_sentences]
        rows_total = int(ref_entries.sum())
        keys = np.empty(rows_total, dtype=np.int64)
        row_start = np.empty(rows_total + 1, dtype=np.int64)
        max_count = np.empty(rows_total, dtype=np.int32)
        row_ref = np.empty(rows_total, dtype=np.int32)
        row_count = np.empty(rows_total, dtype=np.int32)
        set_start = np.zeros(num_sets + 1, dtype=np.int64)
        set_rows = np.zeros(num_sets + 1, dtype=np.int64)
        if num_sets and len(ref_entries):
            np.cumsum(np.add.reduceat(ref_entries, self.refset_offsets[:-1]), out=set_rows[1:])

        def table_chunk(bounds: tuple[int, int]):
            lo, hi = bounds
            r_lo, r_hi = self.refset_offsets[lo], self.refset_offsets[hi]
            owner, entry = self.expand(self.refset_sentences[r_lo:r_hi])  # set order, entries by id
            ref_set = np.repeat(np.arange(hi - lo, dtype=np.int64), set_sizes[lo:hi])
            position = (np.arange(r_lo, r_hi) - self.refset_offsets[lo:hi][ref_set])[owner]
            local = ref_set[owner] * g + self.entry_ngram[entry]
            counts = self.entry_count[entry]
            width = int(set_sizes[lo:hi].max())
            if width > 1:  # several references: interleave them by n-gram, keeping reference order
                order = np.argsort(local * width + position)
                local, position, counts = local[order], position[order], counts[order]
            starts = run_starts(local)
            top = np.maximum.reduceat(counts, starts) if len(starts) else counts[:0]
            distinct = local[starts]
            return distinct + lo * g, starts, top, position, counts, np.bincount(distinct // g, minlength=hi - lo)

        chunks = _chunks(set_rows, ENTRY_CHUNK)
        for (lo, hi), (chunk_keys, starts, top, position, counts, per_set) in zip(
                chunks, thread_map(table_chunk, chunks, self.threads)):
            base, filled = set_start[lo], set_rows[lo]
            keys[base:base + len(chunk_keys)] = chunk_keys
            row_start[base:base + len(chunk_keys)] = starts + filled
            max_count[base:base + len(chunk_keys)] = top
            row_ref[filled:filled + len(position)] = position
            row_count[filled:filled + len(position)] = counts
            np.cumsum(per_set, out=set_start[lo + 1:hi + 1])
            set_start[lo + 1:hi + 1] += base
        n_keys = int(set_start[-1])
        row_start[n_keys] = rows_total
        return RefsetTable(keys[:n_keys], row_start[:n_keys + 1], max_count[:n_keys], row_ref, row_count, set_start)

    def document_frequency(self) -> np.ndarray:
        """``[G]`` number of items whose references contain each n-gram (CIDEr's DF)."""
        table, g = self.refset_table(), self.num_ngrams

        def df_chunk(lo: int) -> np.ndarray:
            keys = table.keys[lo:lo + ENTRY_CHUNK]
            return np.bincount(keys % g, weights=self.refset_items[keys // g].astype(np.float64), minlength=g)

        df = np.zeros(g, dtype=np.float64)
        for part in thread_map(df_chunk, range(0, len(table.keys), ENTRY_CHUNK), self.threads):
            df += part  # chunk order, as one pass would add
        return df

    def cider_weights(self) -> np.ndarray:
        """``[G]`` CIDEr-D's ``log(items) - log(max(1, df))`` per n-gram (cached)."""
        if "weights" not in self._cache:
            ref_len = np.log(float(self.num_items)) if self.num_items else 0.0
            self._cache["weights"] = ref_len - np.log(np.maximum(1.0, self.document_frequency()))
        return self._cache["weights"]

    def sentence_norms(self) -> np.ndarray:
        """``[U, max_n]`` L2 norm of each distinct sentence's TF-IDF vector per order (cached)."""
        if "norms" not in self._cache:
            n, weight = self.max_n, self.cider_weights()
            order = self.ngram_order.astype(np.int64) - 1
            sq = np.zeros(len(self.lengths) * n)

            def norms_chunk(bounds: tuple[int, int]) -> None:
                lo, hi = bounds
                a, b = self.entry_offsets[lo], self.entry_offsets[hi]
                gid = self.entry_ngram[a:b]
                values = self.entry_count[a:b] * weight[gid]
                sentence = np.repeat(np.arange(hi - lo, dtype=np.int64), np.diff(self.entry_offsets[lo:hi + 1]))
                sq[lo * n:hi * n] = np.bincount(sentence * n + order[gid], weights=values * values,
                                                minlength=(hi - lo) * n)

            thread_run(norms_chunk, _chunks(self.entry_offsets, ENTRY_CHUNK), self.threads)
            self._cache["norms"] = np.sqrt(sq).reshape(len(self.lengths), n)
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
        clipped, dots = np.zeros((items, n)), np.zeros((items, width, n))

        def match_chunk(chunk: np.ndarray) -> None:
            local, entry, pos = self._hyp_matches(chunk)
            gid = self.entry_ngram[entry]
            order = self.ngram_order[gid]
            count = self.entry_count[entry]
            clipped[chunk] = np.bincount(local * n + order - 1, weights=np.minimum(count, table.max_count[pos]),
                                         minlength=len(chunk) * n).reshape(len(chunk), n)
            k, row = expand_ranges(table.row_start[pos], table.row_start[pos + 1])
            w = weight[gid[k]]
            vh, vr = count[k] * w, table.row_count[row] * w  # pycocoevalcap: float(tf) * (ref_len - df)
            dots[chunk] = np.bincount((local[k] * width + table.row_ref[row]) * n + order[k] - 1,
                                      weights=np.minimum(vh, vr) * vr,
                                      minlength=len(chunk) * width * n).reshape(len(chunk), width, n)

        thread_run(match_chunk, self._item_chunks(), self.threads)
        self._cache["match"] = (clipped, dots)
        return self._cache["match"]

    def _item_chunks(self) -> list[np.ndarray]:
        """Items in the order of their reference sets (stable), cut into chunks of about :data:`MATCH_CHUNK` entries.

        The keys of one chunk then fall in a narrow, cache-resident slice of the table.
        """
        by_set = np.argsort(self.item_refset, kind="stable")
        cumulative = np.zeros(len(by_set) + 1, dtype=np.int64)
        np.cumsum(np.diff(self.entry_offsets)[self.hyp_sentence[by_set]], out=cumulative[1:])
        return [by_set[lo:hi] for lo, hi in _chunks(cumulative, MATCH_CHUNK)]

    def _hyp_matches(self, chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hypothesis entries of ``chunk``'s items that their reference set also has.

        Returns:
            ``(owner, entry, pos)``, item-major with entries in order: the item's position
            in ``chunk``, the entry index and the index of its key in :attr:`RefsetTable.keys`.
        """
        table, g = self.refset_table(), self.num_ngrams
        owner, entry = self.expand(self.hyp_sentence[chunk])
        sets = self.item_refset[chunk]
        first, last = table.set_start[sets[0]], table.set_start[sets[-1] + 1]
        keys = sets[owner] * g + self.entry_ngram[entry]
        window = table.keys[first:last]
        pos = np.minimum(np.searchsorted(window, keys), max(len(window) - 1, 0))
        found = np.flatnonzero(window[pos] == keys) if len(window) else np.zeros(0, dtype=np.int64)
        return owner[found], entry[found], pos[found] + first


def _chunks(offsets: np.ndarray, per_chunk: int) -> list[tuple[int, int]]:
    """Consecutive ranges ``[lo, hi)`` of CSR rows holding about ``per_chunk`` elements each.

    Args:
        offsets: ``[R + 1]`` non-decreasing CSR offsets.
        per_chunk: target number of elements per range (a larger row gets a range alone).
    """
    rows = len(offsets) - 1
    bounds = [0]
    while bounds[-1] < rows:
        target = offsets[bounds[-1]] + per_chunk
        bounds.append(max(int(np.searchsorted(offsets, target, side="right")) - 1, bounds[-1] + 1))
        bounds[-1] = min(bounds[-1], rows)
    return list(zip(bounds[:-1], bounds[1:]))


def _first_seen_ids(start: int = 0) -> defaultdict:
    """A dict that numbers keys in order of first lookup: one C-level hashing pass per key list."""
    return defaultdict(itertools.count(start).__next__)


def _token_ids(sentences: list[str]) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """``(ids [T], lengths [U], vocabulary size, space_split)`` of the ``str.split()`` tokens.

    ``space_split`` says whether every non-empty sentence splits the same on single
    spaces (pycocoevalcap's ROUGE-L tokens): no other whitespace, no runs of spaces, no
    leading or trailing space. Checked once on the joined text.
    """
    joined = " ".join(filter(None, sentences))
    space_split = (joined[:1] != " " and joined[-1:] != " " and "  " not in joined
                   and not any(c in joined for c in _WHITESPACE_BUT_SPACE))
    if space_split:  # words are separated by single spaces: count them instead of splitting
        lengths = np.fromiter(map(str.count, sentences, repeat(" ")), dtype=np.int64, count=len(sentences)) + 1
        lengths[np.fromiter(map(len, sentences), dtype=np.int64, count=len(sentences)) == 0] = 0
    else:
        lengths = np.fromiter(map(len, map(str.split, sentences)), dtype=np.int64, count=len(sentences))
    words = joined.split()  # the words of every sentence, in order
    vocab = _first_seen_ids(start=1)  # 0 is never a token id
    ids = np.fromiter(map(vocab.__getitem__, words), dtype=np.int32, count=len(words))
    return ids, lengths, len(vocab), space_split


_WHITESPACE_BUT_SPACE = (
    "\t\n\x0b\x0c\r\x1c\x1d\x1e\x1f\x85\xa0\u1680\u2000\u2001\u2002\u2003\u2004\u2005\u2006"
    "\u2007\u2008\u2009\u200a\u2028\u2029\u202f\u205f\u3000"
)
"""Every character ``str.split()`` splits on, except the space (tests check it against ``str.isspace``)."""


def _relabel(values: np.ndarray, space: int) -> tuple[np.ndarray, int]:
    """Dense ids (from 0, in the order of the values) of the ints in ``[0, space)``, by one sort.

    ``space`` marks positions without an n-gram: they get an id that nothing reads.
    Returns ``(ids, number of distinct values below space)``.
    """
    if len(values) == 0:
        return np.zeros(0, dtype=np.int32), 0
    order = np.argsort(values)
    ordered = values[order]
    new = np.empty(len(values), dtype=bool)
    new[:1] = True
    np.not_equal(ordered[1:], ordered[:-1], out=new[1:])
    new &= ordered != space
    ids = np.empty(len(values), dtype=np.int32)
    ids[order] = np.cumsum(new, dtype=np.int32) - 1
    return ids, int(new.sum())


def _count_ngrams(tokens: np.ndarray, lengths: np.ndarray, max_n: int, vocab: int,
                  threads: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-sentence n-gram counts: ``(entry_offsets, entry_ngram, entry_count, ngram_order)``.

    An order-``k`` n-gram's id is the rank of ``(id of its first k-1 tokens, last token)``,
    so ids follow the lexicographic order of the token sequences, order by order, without
    packing ``max_n`` token ids into one integer (any vocabulary size). Ids live in a
    ``[max_n, T]`` array indexed by the n-gram's first token; each sentence's entries are
    then sorted by id and counted, over chunks of sentences.
    """
    num_tokens = len(tokens)
    offsets = np.zeros(len(lengths) + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    index_type = np.int32 if num_tokens < 2**31 else np.int64
    remaining = np.repeat(offsets[1:].astype(index_type), lengths)  # tokens left in the sentence, itself included
    remaining -= np.arange(num_tokens, dtype=index_type)
    ids = np.empty((max_n, num_tokens), dtype=np.int32)
    ids[0] = tokens - 1
    sizes = [vocab]
    spans = [(a, min(a + ENTRY_CHUNK, num_tokens)) for a in range(0, num_tokens, ENTRY_CHUNK)]
    for k in range(1, max_n):
        space = sizes[-1] * (vocab + 1)
        value_type = np.int64 if space >= 2**31 - 1 else np.int32

        def pairs(span: tuple[int, int], k: int = k, space: int = space, value_type=value_type) -> np.ndarray:
            """``(id of the (k)-gram at p, token p + k)`` packed, for positions ``p`` in the span."""
            a = span[0]
            b = max(a, min(span[1], num_tokens - k))
            pair = ids[k - 1, a:b].astype(value_type)
            pair *= vocab + 1
            pair += tokens[a + k:b + k]
            np.copyto(pair, value_type(space), where=remaining[a:b] <= k)  # would cross its sentence's end
            return pair

        if space <= _DENSE_TABLE_LIMIT:  # relabel with a lookup table, chunk by chunk
            seen = np.zeros(space + 1, dtype=bool)

            def mark(span: tuple[int, int], pairs=pairs, seen=seen) -> None:
                seen[pairs(span)] = True

            thread_run(mark, spans, threads)
            seen[space] = False
            table = np.cumsum(seen, dtype=np.int32)

            def look_up(span: tuple[int, int], pairs=pairs, table=table, k: int = k) -> None:
                pair = pairs(span)
                ids[k, span[0]:span[0] + len(pair)] = table[pair] - 1

            thread_run(look_up, spans, threads)
            sizes.append(int(table[-1]))
        else:
            m = max(num_tokens - k, 0)
            ids[k, :m], size = _relabel(np.concatenate([pairs(span) for span in spans]) if spans else
                                        np.zeros(0, dtype=value_type), space)
            sizes.append(size)
    first_id = np.r_[0, np.cumsum(sizes)[:-1]].astype(np.int64)
    total = max(int(sum(sizes)), 1)
    ngram_order = np.repeat(np.arange(1, max_n + 1, dtype=np.int64), sizes)
    positions = int(np.maximum(lengths[:, None] - np.arange(max_n)[None, :], 0).sum()) if len(lengths) else 0
    entry_ngram = np.empty(positions, dtype=np.int32 if total < 2**31 else np.int64)
    entry_count = np.empty(positions, dtype=np.int32)
    entry_offsets = np.zeros(len(lengths) + 1, dtype=np.int64)
    sentence_of = np.repeat(np.arange(len(lengths), dtype=index_type), lengths)
    orders = np.arange(1, max_n + 1, dtype=index_type)[:, None]
    shift = max(int(total - 1).bit_length(), 1)  # key = local sentence << shift | n-gram id
    mask = (1 << shift) - 1

    def count_chunk(bounds: tuple[int, int]):
        lo, hi = bounds
        t_lo, t_hi = offsets[lo], offsets[hi]
        keys = np.left_shift((sentence_of[None, t_lo:t_hi] - lo).astype(np.int64), shift)
        keys = keys | (ids[:, t_lo:t_hi] + first_id[:, None])
        keys = np.sort(keys[remaining[None, t_lo:t_hi] >= orders])
        runs = run_starts(keys)
        distinct = keys[runs]
        return distinct & mask, np.diff(np.append(runs, len(keys))), np.bincount(distinct >> shift, minlength=hi - lo)

    chunks = _chunks(offsets, ENTRY_CHUNK // max_n)
    filled = 0
    for (lo, hi), (ngram, count, per_sentence) in zip(chunks, thread_map(count_chunk, chunks, threads)):
        end = filled + len(ngram)
        entry_ngram[filled:end] = ngram
        entry_count[filled:end] = count
        np.cumsum(per_sentence, out=entry_offsets[lo + 1:hi + 1])
        entry_offsets[lo + 1:hi + 1] += filled
        filled = end
    return entry_offsets, entry_ngram[:filled], entry_count[:filled], ngram_order


def corpus_ngrams(hypotheses: list[str], references: list[list[str]], max_n: int = 4,
                  threads: int = 1) -> CorpusNgrams:
    """Count the n-grams of a corpus once, for BLEU and CIDEr-D (and the tokens for ROUGE-L).

    Args:
        hypotheses: one (tokenized) hypothesis per item.
        references: the (tokenized) references of each item.
        max_n: highest n-gram order.
        threads: threads for the chunked numpy passes (here and in the statistics computed
            from the result later); the values do not depend on it.

    Returns:
        The sparse counts as a :class:`CorpusNgrams`.
    """
    with paused_gc():
        return _corpus_ngrams(hypotheses, references, max_n, threads)


def _corpus_ngrams(hypotheses: list[str], references: list[list[str]], max_n: int, threads: int) -> CorpusNgrams:
    keys = list(map(tuple, references))
    refsets = _first_seen_ids()
    item_refset = np.fromiter(map(refsets.__getitem__, keys), dtype=np.int64, count=len(keys))
    set_sizes = np.fromiter(map(len, refsets), dtype=np.int64, count=len(refsets))
    refset_offsets = np.zeros(len(refsets) + 1, dtype=np.int64)
    np.cumsum(set_sizes, out=refset_offsets[1:])
    index = _first_seen_ids()  # hypotheses first, then the references of each set in order
    hyp_sentence = np.fromiter(map(index.__getitem__, hypotheses), dtype=np.int64, count=len(hypotheses))
    refset_sentences = np.fromiter(map(index.__getitem__, chain.from_iterable(refsets)), dtype=np.int64,
                                   count=int(set_sizes.sum()))
    sentences = list(index)
    tokens, lengths, vocab, space_split = _token_ids(sentences)
    offsets, ngram, count, ngram_order = _count_ngrams(tokens, lengths, max_n, vocab, threads)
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
        sentences=sentences,
        token_ids=tokens,
        space_split=space_split,
        threads=threads,
    )
