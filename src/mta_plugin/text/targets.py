"""Turn ground-truth captions into BLA targets T(o_m) with a frozen text encoder.

The encoder is never a submodule of the user's model (its weights must not
enter checkpoints or optimizers). Encoded captions are memoised in memory, and
on disk when a cache directory is configured (``mta.text_cache_dir``), so each
unique caption is encoded once across steps, epochs and runs.

Every caption is encoded the same way whichever path meets it first (a step, a
warm-up, ``mta-cache-text``): alone, unless the encoder is batch-invariant (see
:func:`~mta_plugin.text.protocol.encode_exact`). A run with a cold cache, a warm
one, or none at all therefore trains on bitwise-equal targets.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from mta_plugin.text.cache import CaptionEmbeddingCache
from mta_plugin.text.protocol import encode_exact


class TextTargets:
    """Caption → embedding lookup with an in-memory memo and an optional on-disk cache.

    Args:
        encoder: The frozen :class:`~mta_plugin.text.TextEncoder`.
        cache_dir: Root of a :class:`CaptionEmbeddingCache`, or ``None`` for memory only.

    Example:
        >>> from mta_plugin.text import HashingTextEncoder
        >>> targets = TextTargets(HashingTextEncoder(dim=4))
        >>> targets(["a car", "a bus", "a car"]).shape
        torch.Size([3, 4])
    """

    def __init__(self, encoder: Any, cache_dir: str | None = None) -> None:
        self.encoder = encoder
        self.dim = int(encoder.dim)
        self._memo: dict[str, torch.Tensor] = {}
        self._disk = CaptionEmbeddingCache(cache_dir, encoder) if cache_dir else None

    def warm(self, captions: Sequence[str], progress: bool = True) -> int:
        """Fill the on-disk cache with ``captions`` before training; returns how many were encoded.

        The cache encodes in its own canonical way (sorted, each caption alone, flushed in
        chunks), so the targets equal those a step would compute. Without a cache
        directory this does nothing (the memo fills lazily) and returns 0.
        """
        if self._disk is None:
            return 0
        return int(self._disk.warm(list(captions), progress=progress))

    def __call__(self, captions: Sequence[str]) -> torch.Tensor:
        """Targets ``[len(captions), dim]`` (float32 CPU), one row per caption in order."""
        missing = sorted(set(c for c in captions if c not in self._memo))
        if missing:
            rows = self._disk.get(missing) if self._disk is not None else encode_exact(self.encoder, missing)
            for caption, row in zip(missing, rows.detach().float().cpu()):
                self._memo[caption] = row
        if not captions:
            return torch.zeros(0, self.dim)
        return torch.stack([self._memo[c] for c in captions])
