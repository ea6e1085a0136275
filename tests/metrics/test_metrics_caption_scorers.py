"""BLEU, CIDEr-D, ROUGE-L and METEOR against pycocoevalcap on the same tokens."""

from __future__ import annotations

import random
import sys

import numpy as np
import pytest

from mta_plugin.errors import MTAConfigError, MTAError
from mta_plugin.metrics.functional import (
    bleu_score,
    caption_scores,
    cider_d,
    ptb_tokenize,
    rouge_l,
    sentence_bleu_scores,
    sentence_cider_d,
    sentence_rouge_l,
)
from mta_plugin.metrics.functional.meteor import (
    MeteorProcessError,
    MeteorScorer,
    MeteorUnavailableError,
    find_java,
)
from mta_plugin.metrics.functional.rouge import _match_masks, lcs_length
from tests.metrics._metrics_helpers import caption, coco_meteor_scores, short_sentence

pytest.importorskip("pycocoevalcap", reason="pycocoevalcap is the caption-score reference")
from benchmarks._reference import coco_caption_scores  # noqa: E402

VOCAB = "a the car truck red blue is parked moving left right of ego near bus".split()


def _corpus(seed: int, n: int, min_len: int = 0, max_len: int = 12):
    rng = random.Random(seed)
    preds = [short_sentence(rng, VOCAB, max_len, min_len) for _ in range(n)]
    targets = [[short_sentence(rng, VOCAB, max_len, min_len) for _ in range(rng.randint(1, 4))] for _ in range(n)]
    return preds, targets


def _edge_corpus():
    preds = ["", "car", "car", "a red car is parked", "a red car is parked", "bus bus bus bus", "the"]
    targets = [["a car"], ["car"], ["a car is here", "car"], ["a red car is parked"], ["a red car is parked"],
               ["bus", "a bus bus"], ["the the the the the"]]
    return preds, targets


@pytest.mark.parametrize("corpus", [_corpus(0, 300), _corpus(1, 50, min_len=1), _corpus(2, 40, 50, 90),
                                    _edge_corpus()],
                         ids=["random", "random-nonempty", "long-captions", "edge-cases"])
def test_scores_equal_pycocoevalcap(corpus):
    preds, targets = corpus
    ref = coco_caption_scores(preds, targets)
    bleu_corpus, bleu_sentences = ref["bleu"]
    for n in range(1, 5):
        assert float(bleu_score(preds, targets, n, tokenizer="none")) == pytest.approx(bleu_corpus[n - 1], abs=1e-9)
    np.testing.assert_allclose(sentence_bleu_scores(preds, targets, tokenizer="none").numpy(),
                               np.array(bleu_sentences).T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sentence_cider_d(preds, targets, tokenizer="none").numpy(), ref["cider"][1],
                               rtol=0, atol=1e-9)
    assert float(cider_d(preds, targets, tokenizer="none")) == pytest.approx(ref["cider"][0], abs=1e-9)
    np.testing.assert_allclose(sentence_rouge_l(preds, targets, tokenizer="none").numpy(), ref["rouge"][1],
                               rtol=0, atol=1e-9)
    assert float(rouge_l(preds, targets, tokenizer="none")) == pytest.approx(ref["rouge"][0], abs=1e-9)


def _whitespace_corpus():
    """Captions whose ``split(" ")`` differs from ``split()``: ROUGE-L must not reuse the n-gram tokens."""
    preds = ["a  red car", "car\tparked", " car", "car ", "", "a\u00a0car", "the car"]
    targets = [["a red car"], ["car parked", "car\tparked"], ["car"], ["car", ""], [""], ["a car"], ["the  car"]]
    return preds, targets


@pytest.mark.parametrize("corpus", [_whitespace_corpus(), _edge_corpus(), _corpus(4, 60)],
                         ids=["odd-whitespace", "edge-cases", "random"])
def test_combined_call_equals_each_scorer_and_pycocoevalcap(corpus):
    """``caption_scores`` shares one token pass between BLEU, CIDEr-D and ROUGE-L: same values as apart."""
    preds, targets = corpus
    ref = coco_caption_scores(preds, targets)
    for workers in (1, 2):
        out = caption_scores(preds, targets, tokenizer="none", workers=workers)
        for n in range(4):
            assert float(out[f"BLEU-{n + 1}"]) == pytest.approx(ref["bleu"][0][n], abs=1e-9)
        assert float(out["CIDEr"]) == pytest.approx(ref["cider"][0], abs=1e-9)
        assert float(out["ROUGE-L"]) == pytest.approx(ref["rouge"][0], abs=1e-9)
    from mta_plugin.metrics.functional._ngrams import corpus_ngrams
    from mta_plugin.metrics.functional.rouge import corpus_rouge_array, sentence_rouge_array

    shared = corpus_rouge_array(corpus_ngrams(preds, [list(t) for t in targets], 4))
    np.testing.assert_array_equal(shared, sentence_rouge_array(preds, [list(t) for t in targets]))
    np.testing.assert_allclose(shared, ref["rouge"][1], rtol=0, atol=1e-12)


def test_whitespace_table_is_what_str_split_splits_on():
    from mta_plugin.metrics.functional._ngrams import _WHITESPACE_BUT_SPACE

    assert _WHITESPACE_BUT_SPACE == "".join(c for c in map(chr, range(0x110000)) if c.isspace() and c != " ")


def test_ngram_ids_follow_the_token_order_on_both_relabel_paths(monkeypatch):
    """Dense-table and sort relabelling give the same ids, in lexicographic order of the n-grams."""
    from mta_plugin.metrics.functional import _ngrams

    preds, targets = _corpus(6, 80, min_len=1)
    table = _ngrams.corpus_ngrams(preds, targets, 4)
    monkeypatch.setattr(_ngrams, "_DENSE_TABLE_LIMIT", 0)
    by_sort = _ngrams.corpus_ngrams(preds, targets, 4)
    for name in ("entry_offsets", "entry_ngram", "entry_count", "ngram_order"):
        np.testing.assert_array_equal(getattr(table, name), getattr(by_sort, name))
    # ids of one order sort as their token sequences (checked by hand on the first sentence)
    words = table.sentences[0].split()
    vocab = {w: i for i, w in enumerate(dict.fromkeys(" ".join(table.sentences).split()), start=1)}
    grams = sorted({tuple(vocab[w] for w in words[i:i + 2]) for i in range(len(words) - 1)})
    lo, hi = table.entry_offsets[0], table.entry_offsets[1]
    bigram_ids = [g for g in table.entry_ngram[lo:hi].tolist() if table.ngram_order[g] == 2]
    assert len(bigram_ids) == len(grams) and bigram_ids == sorted(bigram_ids)


def test_large_vocabulary_takes_the_sort_relabelling_and_still_equals_pycocoevalcap():
    rng = random.Random(9)
    vocab = [f"w{i}" for i in range(60000)]  # bigram space 60000 * 60001 > the lookup-table limit
    preds = [short_sentence(rng, vocab[:50], 10, 1) for _ in range(60)] + [" ".join(vocab[:30000])]
    targets = [[short_sentence(rng, vocab[:50], 10, 1)] for _ in range(60)] + [[" ".join(vocab[30000:])]]
    ref = coco_caption_scores(preds, targets, ("bleu", "cider"))
    np.testing.assert_allclose(sentence_bleu_scores(preds, targets, tokenizer="none").numpy(),
                               np.array(ref["bleu"][1]).T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sentence_cider_d(preds, targets, tokenizer="none").numpy(), ref["cider"][1],
                               rtol=0, atol=1e-9)


def test_ptb_tokenized_captions_and_the_combined_call():
    rng = random.Random(3)
    preds = [caption(rng) for _ in range(120)]
    targets = [[caption(rng) for _ in range(rng.randint(1, 3))] for _ in range(120)]
    ref = coco_caption_scores([ptb_tokenize(p) for p in preds], [[ptb_tokenize(t) for t in ts] for ts in targets])
    out = caption_scores(preds, targets)  # tokenizer="ptb" by default
    for n in range(4):
        assert float(out[f"BLEU-{n + 1}"]) == pytest.approx(ref["bleu"][0][n], abs=1e-9)
    assert float(out["CIDEr"]) == pytest.approx(ref["cider"][0], abs=1e-9)
    assert float(out["ROUGE-L"]) == pytest.approx(ref["rouge"][0], abs=1e-9)


def test_two_workers_give_the_same_values_as_one(monkeypatch):
    """``workers=2`` (ROUGE-L and half the tokenization in forked processes) changes no value."""
    rng = random.Random(5)
    preds = [caption(rng) for _ in range(150)]
    targets = [[caption(rng) for _ in range(rng.randint(1, 3))] for _ in range(150)]
    one = caption_scores(preds, targets, workers=1)
    two = caption_scores(preds, targets, workers=2)
    assert {k: float(v) for k, v in one.items()} == {k: float(v) for k, v in two.items()}
    from mta_plugin.metrics.functional import _parallel

    monkeypatch.setattr(_parallel, "PARALLEL_MIN_ITEMS", 10)
    monkeypatch.setattr(_parallel, "available_cores", lambda: 2)
    monkeypatch.setattr(_parallel.os, "getloadavg", lambda: (0.5, 0.5, 0.5))
    assert _parallel.resolve_workers(None, 150) == 2 and _parallel.resolve_workers(None, 5) == 1
    monkeypatch.setattr(_parallel.os, "getloadavg", lambda: (1.8, 1.0, 1.0))  # no idle core: stay inline
    assert _parallel.resolve_workers(None, 150) == 1 and _parallel.resolve_workers(2, 150) == 2
    with pytest.raises(MTAConfigError, match="`workers`"):
        caption_scores(preds, targets, workers=0)


def test_chunked_and_threaded_passes_give_the_values_of_one_pass(monkeypatch):
    """Tiny chunks (hundreds of them) on one and two threads: bit-identical, and equal to pycocoevalcap."""
    from mta_plugin.metrics.functional import _ngrams, rouge
    from mta_plugin.metrics.functional.bleu import corpus_bleu_array, sentence_bleu_array
    from mta_plugin.metrics.functional.cider import sentence_cider_array
    from mta_plugin.metrics.functional.rouge import corpus_rouge_array, sentence_rouge_array

    preds, targets = _corpus(8, 400, min_len=0)
    targets = [list(t) for t in targets]
    whole = _ngrams.corpus_ngrams(preds, targets, 4)
    expected = (sentence_bleu_array(whole), corpus_bleu_array(whole), sentence_cider_array(whole),
                corpus_rouge_array(whole))
    monkeypatch.setattr(_ngrams, "ENTRY_CHUNK", 64)
    monkeypatch.setattr(_ngrams, "MATCH_CHUNK", 16)
    monkeypatch.setattr(rouge, "LCS_CHUNK", 8)
    for threads in (1, 2):
        corpus = _ngrams.corpus_ngrams(preds, targets, 4, threads=threads)
        assert len(_ngrams._chunks(corpus.entry_offsets, _ngrams.ENTRY_CHUNK)) > 100
        got = (sentence_bleu_array(corpus), corpus_bleu_array(corpus), sentence_cider_array(corpus),
               corpus_rouge_array(corpus))
        for a, b in zip(got, expected):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(sentence_rouge_array(preds, targets, threads=threads), expected[3])
    ref = coco_caption_scores(preds, targets)
    np.testing.assert_allclose(expected[2], ref["cider"][1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(expected[0], np.array(ref["bleu"][1]).T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(expected[3], ref["rouge"][1], rtol=0, atol=1e-12)


def test_a_failing_forked_scorer_raises_in_the_caller():
    from mta_plugin.metrics.functional._parallel import Deferred

    with pytest.raises(ZeroDivisionError):
        Deferred(lambda: 1 / 0, parallel=True).result()


def test_cider_document_frequency_comes_from_the_whole_corpus():
    preds, targets = _corpus(5, 40, min_len=2)
    whole = sentence_cider_d(preds, targets, tokenizer="none").numpy()
    first_half = sentence_cider_d(preds[:20], targets[:20], tokenizer="none").numpy()
    assert not np.allclose(whole[:20], first_half)  # per-batch DF would give other numbers
    np.testing.assert_allclose(whole, coco_caption_scores(preds, targets, ("cider",))["cider"][1], atol=1e-9)


def test_lcs_bit_parallel_against_the_dynamic_programme():
    from pycocoevalcap.rouge.rouge import my_lcs

    rng = random.Random(11)
    for _ in range(300):
        a, b = short_sentence(rng, VOCAB[:5], 30).split(" "), short_sentence(rng, VOCAB[:5], 30).split(" ")
        assert lcs_length(a, _match_masks(b)) == my_lcs(a, b)


def test_single_sample_and_empty_corpus():
    assert float(cider_d(["a car"], [["a car"]], tokenizer="none")) == 0.0  # log(1) document weight
    assert float(rouge_l([], [])) == 0.0
    assert float(bleu_score([], [], 4)) == 0.0


def test_bad_inputs_name_the_argument():
    with pytest.raises(MTAError, match="same length"):
        bleu_score(["a"], [["a"], ["b"]])
    with pytest.raises(MTAError, match=r"`target\[0\]`"):
        cider_d(["a"], [[]])
    with pytest.raises(MTAError, match=r"`preds\[0\]`"):
        rouge_l([3], [["a"]])
    with pytest.raises(MTAConfigError, match="`n_gram`"):
        bleu_score(["a"], [["a"]], n_gram=5)
    with pytest.raises(MTAConfigError, match="`scorers`"):
        caption_scores(["a"], [["a"]], scorers=("spice",))


def test_missing_java_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("JAVA_HOME", raising=False)
    with pytest.raises(MeteorUnavailableError, match="Java runtime"):
        find_java()
    with pytest.raises(MeteorUnavailableError, match="Java runtime"):
        MeteorScorer()


def test_meteor_equals_pycocoevalcap(coco_meteor, meteor_scorer):
    preds, targets = _corpus(2, 80)
    preds[0] = ""
    ref_corpus, ref_sentences = coco_meteor_scores(coco_meteor, preds, targets)
    corpus, per_sample = meteor_scorer.score(preds, targets)
    assert corpus == pytest.approx(ref_corpus, abs=1e-12)
    np.testing.assert_allclose(per_sample, ref_sentences, rtol=0, atol=1e-12)


_FAKE_JAVA = """#!{python}
import os, sys
state = os.environ["FAKE_METEOR_STATE"]
runs = int(open(state).read()) if os.path.exists(state) else 0
open(state, "w").write(str(runs + 1))
for line in sys.stdin:
    if runs < int(os.environ["FAKE_METEOR_CRASHES"]):
        sys.exit(3)  # dies on its first input, like a JVM killed mid-run
    if line.startswith("SCORE"):
        print("1.0 2.0", flush=True)
    elif line.startswith("EVAL"):
        for _ in range(line.count("|||")):
            print(0.5, flush=True)
        print(0.25, flush=True)
"""


def _fake_meteor(tmp_path, monkeypatch, crashes: int) -> MeteorScorer:
    java = tmp_path / "java"
    java.write_text(_FAKE_JAVA.format(python=sys.executable))
    java.chmod(0o755)
    jar = tmp_path / "meteor-1.5.jar"
    jar.write_text("not a jar")
    monkeypatch.setenv("FAKE_METEOR_STATE", str(tmp_path / "runs"))
    monkeypatch.setenv("FAKE_METEOR_CRASHES", str(crashes))
    return MeteorScorer(jar=jar, java=str(java))


def test_meteor_restarts_a_process_that_died(tmp_path, monkeypatch):
    with _fake_meteor(tmp_path, monkeypatch, crashes=1) as meteor:
        corpus, per_sample = meteor.score(["a b", "c"], [["a b"], ["c", "d"]])
        assert corpus == 0.25 and per_sample.tolist() == [0.5, 0.5]
        assert (tmp_path / "runs").read_text() == "2"  # one crash, one restart
        meteor.score(["a"], [["a"]])  # the restarted process is reused
        assert (tmp_path / "runs").read_text() == "2"


def test_meteor_gives_up_after_one_restart(tmp_path, monkeypatch):
    with _fake_meteor(tmp_path, monkeypatch, crashes=5) as meteor:
        with pytest.raises(MeteorProcessError, match="Expected METEOR"):
            meteor.score(["a"], [["a"]])
