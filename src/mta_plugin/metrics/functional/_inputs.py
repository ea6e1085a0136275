"""Argument checks shared by the caption scorers (one place, one message style)."""

from __future__ import annotations

from collections.abc import Sequence

from mta_plugin.errors import MTAError
from mta_plugin.metrics.functional.tokenize import tokenize_all


def caption_inputs(
    preds: Sequence[str], target: Sequence[str] | Sequence[Sequence[str]], tokenizer: str
) -> tuple[list[str], list[list[str]]]:
    """Validate and tokenize ``(preds, target)`` for the caption scorers.

    Args:
        preds: one hypothesis per sample.
        target: the references of each sample: a string or a non-empty list of strings.
        tokenizer: ``"ptb"``, ``"tod3cap"`` or ``"none"``.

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
    refs: list[list[str]] = []
    for i, (pred, ref) in enumerate(zip(preds, target)):
        if not isinstance(pred, str):
            raise MTAError(f"Expected `preds[{i}]` to be a string, got {type(pred).__name__}")
        ref_list = [ref] if isinstance(ref, str) else list(ref)
        if not ref_list or not all(isinstance(r, str) for r in ref_list):
            raise MTAError(f"Expected `target[{i}]` to be a non-empty list of strings, got {ref!r}")
        refs.append(ref_list)
    flat = tokenize_all([r for rs in refs for r in rs], tokenizer)
    out_refs, pos = [], 0
    for rs in refs:
        out_refs.append(flat[pos:pos + len(rs)])
        pos += len(rs)
    return tokenize_all(list(preds), tokenizer), out_refs
