"""Argument checks shared by the caption scorers (one place, one message style)."""

from __future__ import annotations

from collections.abc import Sequence
from itertools import accumulate, chain

from mta_plugin.errors import MTAError
from mta_plugin.metrics.functional._parallel import paused_gc
from mta_plugin.metrics.functional.tokenize import tokenize_all


def caption_inputs(
    preds: Sequence[str], target: Sequence[str] | Sequence[Sequence[str]], tokenizer: str,
    workers: int | None = 1,
) -> tuple[list[str], list[list[str]]]:
    """Validate and tokenize ``(preds, target)`` for the caption scorers.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample: a string or a non-empty list of strings.
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.
        workers: processes for the PTB tokenization (see ``tokenize_all``).

    Returns:
        The tokenized hypotheses and reference lists.

    Raises:
        MTAError: if the lengths differ, a sample has no reference or an entry is not a string.
    """
    if isinstance(preds, str) or not isinstance(preds, Sequence):
        raise MTAError(f"Expected `preds` to be a list of strings, got {type(preds).__name__}")
    if isinstance(target, str) or not isinstance(target, Sequence):
        raise MTAError(f"Expected `target` to be a list of reference lists, got {type(target).__name__}")
    if len(preds) != len(target):
        raise MTAError(
            f"Expected `preds` and `target` to have the same length, got {len(preds)} and {len(target)}"
        )
    with paused_gc():
        return _checked_and_tokenized(preds, target, tokenizer, workers)


def _all_str_types(values: list) -> bool:
    """Whether every value is a ``str`` (checked per distinct type: fast on a million captions)."""
    return all(issubclass(t, str) for t in set(map(type, values)))


def _checked_and_tokenized(preds: Sequence[str], target: Sequence, tokenizer: str,
                           workers: int | None) -> tuple[list[str], list[list[str]]]:
    refs = [[ref] if isinstance(ref, str) else list(ref) for ref in target]
    if not _all_str_types(preds):
        i = next(i for i, p in enumerate(preds) if not isinstance(p, str))
        raise MTAError(f"Expected `preds[{i}]` to be a string, got {type(preds[i]).__name__}")
    counts = list(map(len, refs))
    flat = list(chain.from_iterable(refs))
    if 0 in counts or not _all_str_types(flat):
        i = next(i for i, rs in enumerate(refs) if not rs or not all(isinstance(r, str) for r in rs))
        raise MTAError(f"Expected `target[{i}]` to be a non-empty list of strings, got {target[i]!r}")
    tokenized = tokenize_all([*preds, *flat], tokenizer, workers)  # one pass: shared chunks, one fork
    hyps, flat = tokenized[:len(preds)], tokenized[len(preds):]
    ends = list(accumulate(counts))
    return hyps, [flat[end - count:end] for end, count in zip(ends, counts)]
