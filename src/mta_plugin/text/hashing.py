"""A dependency-free, deterministic stand-in text encoder for tests and smoke runs."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from mta_plugin.errors import MTAConfigError
from mta_plugin.text._io import check_captions
from mta_plugin.text.protocol import check_embeddings


class HashingTextEncoder:
    """Maps each caption to a fixed pseudo-random vector seeded by its SHA-256.

    The vectors carry **no meaning** (similar captions are not close); use this
    encoder only where the pipeline, not the semantics, is under test: unit
    tests, CI smoke runs, benchmarks of everything but the encoder. It loads
    nothing, is identical across processes and machines, and costs microseconds.

    Args:
        dim: Embedding size.
        seed: Changes every vector (and the identity).
        normalize: L2-normalise the vectors.

    Example:
        >>> encoder = HashingTextEncoder(dim=4)
        >>> torch.equal(encoder.encode(["a car"]), encoder.encode(["a car"]))
        True
        >>> encoder.identity
        'hashing:dim4:seed0:l2'
    """

    def __init__(self, dim: int = 64, *, seed: int = 0, normalize: bool = True) -> None:
        if not isinstance(dim, int) or dim < 1:
            raise MTAConfigError(f"Expected `dim` to be a positive int, got {dim!r}")
        if not isinstance(seed, int):
            raise MTAConfigError(f"Expected `seed` to be an int, got {seed!r}")
        self._dim = dim
        self._seed = seed
        self._normalize = bool(normalize)
        norm = "l2" if self._normalize else "raw"
        self._identity = f"hashing:dim{dim}:seed{seed}:{norm}"

    @property
    def identity(self) -> str:
        """``hashing:dim<dim>:seed<seed>:<l2|raw>``."""
        return self._identity

    @property
    def batch_invariant(self) -> bool:
        """Each row is computed from its caption alone, so callers may batch freely.

        A subclass that overrides ``encode`` loses the claim unless it restates it.
        """
        return type(self).encode is HashingTextEncoder.encode

    @property
    def dim(self) -> int:
        """Embedding size."""
        return self._dim

    def vector(self, caption: str) -> torch.Tensor:
        """The vector of one caption (what :meth:`encode` returns for it)."""
        digest = hashlib.sha256(f"{self._seed}\n{caption}".encode("utf-8", "surrogatepass"))
        generator = torch.Generator().manual_seed(int.from_bytes(digest.digest()[:8], "little"))
        row = torch.randn(self._dim, generator=generator)
        return F.normalize(row, dim=0) if self._normalize else row

    def encode(self, captions: Sequence[str]) -> torch.Tensor:
        """Embed ``captions``; returns a float32 CPU tensor ``[len(captions), dim]``."""
        captions = check_captions(captions)
        if not captions:
            return torch.zeros(0, self._dim)
        out = torch.stack([self.vector(caption) for caption in captions])
        return check_embeddings(out, len(captions), self._dim, self._identity)

    def __repr__(self) -> str:
        return f"HashingTextEncoder(identity={self._identity!r})"
