"""Frozen text encoders ``T`` for BLA and the on-disk caption-embedding cache.

Every encoder follows :class:`TextEncoder` (``identity``, ``dim``,
``encode(captions) -> float32 CPU [n, dim]``) and is a plain object, not an
``nn.Module``: keep it (or a :class:`CaptionEmbeddingCache` around it) in a
plain attribute of your LightningModule or callback and it never enters the
model's ``state_dict``, optimizer, DDP sync or exported graph.

Example:
    >>> import tempfile
    >>> from mta_plugin.text import CaptionEmbeddingCache, build_text_encoder
    >>> encoder = build_text_encoder({"kind": "hashing", "dim": 16})
    >>> targets = CaptionEmbeddingCache(tempfile.mkdtemp(), encoder).get(["a car", "a bus"])
    >>> targets.shape
    torch.Size([2, 16])
"""

from mta_plugin.text.cache import CacheStats, CaptionEmbeddingCache, caption_key
from mta_plugin.text.factory import ENCODER_KINDS, build_text_encoder
from mta_plugin.text.hashing import HashingTextEncoder
from mta_plugin.text.hf_clip import HFCLIPTextEncoder
from mta_plugin.text.minilm import MiniLMTextEncoder, packaged_minilm_path
from mta_plugin.text.precomputed import MissingEmbeddingError, PrecomputedTextEmbeddings
from mta_plugin.text.protocol import TextEncoder, check_embeddings, encode_exact, is_batch_invariant
from mta_plugin.text.targets import TextTargets

__all__ = [
    "ENCODER_KINDS",
    "CacheStats",
    "CaptionEmbeddingCache",
    "HFCLIPTextEncoder",
    "HashingTextEncoder",
    "MiniLMTextEncoder",
    "MissingEmbeddingError",
    "PrecomputedTextEmbeddings",
    "TextEncoder",
    "TextTargets",
    "build_text_encoder",
    "caption_key",
    "check_embeddings",
    "encode_exact",
    "is_batch_invariant",
    "packaged_minilm_path",
]
