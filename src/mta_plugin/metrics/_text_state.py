"""Strings as uint8 tensors, so torchmetrics' tensor gathering syncs them across ranks.

Each string is stored UTF-8 encoded and terminated by ``"\\n"`` (newlines inside a
caption become spaces), so chunks from several updates or ranks concatenate safely.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def encode_texts(texts: Sequence[str]) -> torch.Tensor:
    """Encode strings into one uint8 tensor.

    Example:
        >>> decode_texts(torch.cat([encode_texts(["a b", ""]), encode_texts(["c"])]))
        ['a b', '', 'c']
    """
    joined = "\n".join(texts) + "\n" if len(texts) else ""
    if joined.count("\n") != len(texts):  # a caption holds a newline (tokenized ones never do)
        joined = "".join(t.replace("\n", " ") + "\n" for t in texts)
    data = joined.encode("utf-8")
    return torch.frombuffer(bytearray(data), dtype=torch.uint8) if data else torch.zeros(0, dtype=torch.uint8)


def decode_texts(data: torch.Tensor) -> list[str]:
    """Decode what :func:`encode_texts` (or a concatenation of its outputs) produced."""
    if data.numel() == 0:
        return []
    return bytes(data.cpu().numpy().tobytes()).decode("utf-8").split("\n")[:-1]


def cat_state(value: torch.Tensor | list[torch.Tensor], dtype: torch.dtype) -> torch.Tensor:
    """A list state (before sync) or a concatenated state (after sync) as one tensor."""
    if isinstance(value, torch.Tensor):
        return value.to(dtype)
    return torch.cat([v.to(dtype) for v in value]) if value else torch.zeros(0, dtype=dtype)
