"""All COCO caption scores of one corpus in one call, sharing the n-gram counts."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mta_plugin.errors import MTAConfigError
from mta_plugin.metrics.functional._inputs import caption_inputs
from mta_plugin.metrics.functional._ngrams import CorpusNgrams, corpus_ngrams
from mta_plugin.metrics.functional._parallel import resolve_workers
from mta_plugin.metrics.functional.bleu import corpus_bleu_array
from mta_plugin.metrics.functional.cider import sentence_cider_array
from mta_plugin.metrics.functional.meteor import MeteorScorer, shared_meteor_scorer
from mta_plugin.metrics.functional.rouge import corpus_rouge_array, sentence_rouge_array

CAPTION_SCORERS = ("bleu", "cider", "rouge", "meteor")


def corpus_statistics(hyps: list[str], refs: list[list[str]], scorers: Sequence[str],
                      workers: int | None) -> tuple[CorpusNgrams | None, np.ndarray | None]:
    """The n-gram counts (for BLEU / CIDEr-D) and the per-item ROUGE-L of tokenized captions.

    ROUGE-L reuses the n-gram pass's token ids; with ``workers=2`` the chunked numpy
    passes of both run on two threads. Same values.

    Returns:
        ``(corpus or None, rouge [I] or None)``, each ``None`` when no listed scorer needs it.
    """
    threads = resolve_workers(workers, len(hyps), processes=False)
    corpus = corpus_ngrams(hyps, refs, 4, threads) if "bleu" in scorers or "cider" in scorers else None
    if "rouge" not in scorers:
        return corpus, None
    return corpus, sentence_rouge_array(hyps, refs, threads=threads) if corpus is None else corpus_rouge_array(corpus)


def caption_scores(
    preds: Sequence[str],
    target: Sequence[str] | Sequence[Sequence[str]],
    scorers: Sequence[str] = ("bleu", "cider", "rouge"),
    tokenizer: str = "ptb",
    meteor: MeteorScorer | None = None,
    workers: int | None = None,
) -> dict[str, torch.Tensor]:
    """Corpus BLEU-1..4, CIDEr-D, ROUGE-L and METEOR as pycocoevalcap's ``COCOEvalCap`` reports them.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample.
        scorers: any of ``"bleu"``, ``"cider"``, ``"rouge"``, ``"meteor"``.
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.
        meteor: the METEOR process (default: a shared one, started on first use).
        workers: cores to score with: ``1`` runs everything on this thread; ``2`` PTB-tokenizes
            half of the distinct captions in a forked process (where ``fork`` exists) and runs
            the chunked n-gram and ROUGE-L passes on two threads; ``None`` (default) uses 2
            for corpora of at least 20,000 items when the load average leaves a core idle.
            Same values.

    Returns:
        ``{"BLEU-1": ..., "BLEU-4": ..., "CIDEr": ..., "ROUGE-L": ..., "METEOR": ...}`` scalars.

    Raises:
        MTAConfigError: for an unknown scorer or a bad ``workers``.

    Example:
        >>> out = caption_scores(["a red car", "a man walks"], [["a red car"], ["a man is walking"]])
        >>> sorted(out)
        ['BLEU-1', 'BLEU-2', 'BLEU-3', 'BLEU-4', 'CIDEr', 'ROUGE-L']
    """
    if isinstance(scorers, str) or not scorers or any(s not in CAPTION_SCORERS for s in scorers):
        raise MTAConfigError(f"Expected `scorers` to be a non-empty list from {CAPTION_SCORERS}, got {scorers!r}")
    hyps, refs = caption_inputs(preds, target, tokenizer, workers)
    corpus, rouge = corpus_statistics(hyps, refs, scorers, workers)
    out: dict[str, torch.Tensor] = {}
    if corpus is not None:
        if "bleu" in scorers:
            for k, value in enumerate(corpus_bleu_array(corpus, 4)):
                out[f"BLEU-{k + 1}"] = torch.tensor(value, dtype=torch.float64)
        if "cider" in scorers:
            values = sentence_cider_array(corpus)
            out["CIDEr"] = torch.tensor(values.mean() if len(values) else 0.0, dtype=torch.float64)
    if rouge is not None:
        out["ROUGE-L"] = torch.tensor(rouge.mean() if len(rouge) else 0.0, dtype=torch.float64)
    if "meteor" in scorers:
        out["METEOR"] = torch.tensor((meteor or shared_meteor_scorer()).score(hyps, refs)[0],
                                     dtype=torch.float64)
    return out
