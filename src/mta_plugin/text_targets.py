"""Turn ground-truth captions into BLA targets T(o_m) with a frozen text encoder.

The encoder is never a submodule of the user's model (its weights must not
enter checkpoints or optimizers). Encoded captions are memoised in memory, and
on disk when a cache directory is configured (``mta.text_cache_dir``), so each
unique caption is encoded once across steps, epochs and runs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

from mta_plugin.errors import MTAConfigError


def build_text_encoder(spec: Any) -> Any:
    """Instantiate a text encoder from an object, a Hydra ``_target_`` node or a ``{kind: ...}`` node."""
    if spec is None:
        spec = {"kind": "minilm"}
    if hasattr(spec, "encode") and hasattr(spec, "dim"):
        return spec
    if isinstance(spec, Mapping):
        if "_target_" in spec:
            from hydra.utils import instantiate

            return instantiate(dict(spec))
        from mta_plugin.text import build_text_encoder as build_from_kind

        return build_from_kind(dict(spec))
    raise MTAConfigError(
        "Expected `mta.text_encoder` to be a text encoder object, a `_target_` node or "
        f"a `{{kind: minilm|hf_clip|precomputed}}` node, got {type(spec).__name__}"
    )


class TextTargets:
    """Caption → embedding lookup with an in-memory memo and an optional on-disk cache."""

    def __init__(self, encoder: Any, cache_dir: str | None = None) -> None:
        self.encoder = encoder
        self.dim = int(encoder.dim)
        self._memo: dict[str, torch.Tensor] = {}
        self._disk = None
        if cache_dir:
            from mta_plugin.text import CaptionEmbeddingCache

            self._disk = CaptionEmbeddingCache(cache_dir, encoder)

    def warm(self, captions: Sequence[str], progress: bool = True) -> int:
        """Fill the on-disk cache with ``captions`` before training; returns how many were encoded.

        The distinct captions are encoded in sorted order, so the batches they are encoded in, and
        with them the last bits of each embedding (padding changes a transformer's arithmetic), do
        not depend on which step first met a caption: a run with a cold cache and a run with a warm
        one train on bitwise-equal targets. Without a cache directory this does nothing (the memo
        fills lazily) and returns 0.
        """
        if self._disk is None:
            return 0
        return int(self._disk.warm(sorted(set(captions)), progress=progress))

    def __call__(self, captions: Sequence[str]) -> torch.Tensor:
        missing = list(dict.fromkeys(c for c in captions if c not in self._memo))
        if missing:
            rows = self._disk.get(missing) if self._disk is not None else self.encoder.encode(missing)
            for caption, row in zip(missing, rows.detach().float().cpu()):
                self._memo[caption] = row
        if not captions:
            return torch.zeros(0, self.dim)
        return torch.stack([self._memo[c] for c in captions])
