"""The one protocol every frozen text encoder of mta_plugin follows.

BLA regresses the Q-Former object token onto ``T(o_m)``, a frozen pretrained
text encoder's embedding of the object's ground-truth caption. Anything with an
``identity``, a ``dim`` and an ``encode`` method can play ``T``.

Keeping encoders out of the model
---------------------------------
Encoders in this package are plain Python objects, **not** ``torch.nn.Module``
instances: assigning one to an attribute of a ``LightningModule``
(``self.text_encoder = MiniLMTextEncoder()``) does not register it as a
submodule, so its weights never enter ``state_dict()``, checkpoints, the
optimizer, DDP's parameter sync, ``.to(device)`` or an exported graph. A user
who writes their own encoder around an ``nn.Module`` should do the same: hold
the module inside a plain wrapper object, never directly as an attribute of
the model being trained.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import torch

from mta_plugin.errors import MTAError, ShapeError


@runtime_checkable
class TextEncoder(Protocol):
    """A frozen caption encoder ``T``.

    Attributes:
        identity: Stable string naming the encoder *and* its weights (and every
            option that changes the output, such as normalisation). Equal
            identities must mean equal embeddings; the caption-embedding cache
            uses it as its key namespace.
        dim: Size of one embedding.

    ``encode(captions)`` returns a float32 CPU tensor ``[len(captions), dim]``
    computed under ``torch.no_grad``; it never requires grad.

    An encoder may also set ``batch_invariant = True`` when a caption's embedding
    never depends on the other captions of the call (a table lookup, a hash);
    without it, :func:`encode_exact` and the caption cache encode one caption at
    a time (see :func:`encode_exact`).
    """

    identity: str
    dim: int

    def encode(self, captions: Sequence[str]) -> torch.Tensor:
        """Embed ``captions``; one row per caption, in order."""
        ...


def check_embeddings(
    embeddings: object, count: int, dim: int, identity: str
) -> torch.Tensor:
    """Validate an encoder's output and return it as a detached float32 CPU tensor.

    Args:
        embeddings: What the encoder returned.
        count: Number of captions that were encoded.
        dim: The encoder's declared ``dim``.
        identity: The encoder's ``identity``, used in error messages.

    Returns:
        ``embeddings`` as a contiguous float32 CPU tensor ``[count, dim]``.

    Raises:
        ShapeError: The output is not a tensor of shape ``[count, dim]``.
        MTAError: The output contains NaN or infinity.

    Example:
        >>> check_embeddings(torch.ones(2, 3, dtype=torch.float64), 2, 3, "demo").dtype
        torch.float32
    """
    if not isinstance(embeddings, torch.Tensor):
        raise ShapeError(
            f"Expected text encoder `{identity}` to return a torch.Tensor, "
            f"got {type(embeddings).__name__}"
        )
    if tuple(embeddings.shape) != (count, dim):
        raise ShapeError(
            f"Expected text encoder `{identity}` to return shape [{count}, {dim}], "
            f"got {list(embeddings.shape)}"
        )
    out = embeddings.detach().to(device="cpu", dtype=torch.float32).contiguous()
    if out.is_inference() and not torch.is_inference_mode_enabled():
        # Inference tensors cannot be saved for backward; a BLA target must be.
        out = out.clone()
    if out.numel() and not bool(torch.isfinite(out).all()):
        bad = int((~torch.isfinite(out)).any(dim=1).sum())
        raise MTAError(
            f"Expected text encoder `{identity}` to return finite embeddings, "
            f"got NaN or infinity in {bad} of {count} rows"
        )
    return out


def is_batch_invariant(encoder: object) -> bool:
    """Whether ``encoder`` declares ``batch_invariant = True`` (a missing attribute means no)."""
    return getattr(encoder, "batch_invariant", False) is True


def encode_exact(encoder: TextEncoder, captions: Sequence[str], batch_size: int = 256) -> torch.Tensor:
    """Embed ``captions`` so that each row does not depend on the others: float32 CPU ``[n, dim]``.

    A transformer's output for one caption changes in its last bits with the
    captions it is batched with (the padding length, and which kernel blocks a
    row falls in), so a caption met in a training step, in ``mta-train``'s
    warm-up or in ``mta-cache-text`` would get three slightly different targets.
    Each caption is therefore encoded alone, unless the encoder declares
    ``batch_invariant = True``, in which case batches of ``batch_size`` are used.

    Example:
        >>> from mta_plugin.text import HashingTextEncoder
        >>> encode_exact(HashingTextEncoder(dim=4), ["a car", "a bus"]).shape
        torch.Size([2, 4])
    """
    captions = list(captions)
    dim, identity = int(encoder.dim), str(encoder.identity)
    step = batch_size if is_batch_invariant(encoder) else 1
    parts = [
        check_embeddings(encoder.encode(captions[i : i + step]), len(captions[i : i + step]), dim, identity)
        for i in range(0, len(captions), step)
    ]
    return torch.cat(parts) if parts else torch.zeros(0, dim)
