"""Builders shared by the text tests (a module of its own, so no test imports conftest)."""

from __future__ import annotations

import string
from pathlib import Path

import torch


def tiny_clip_vocab() -> tuple[dict[str, int], list[tuple[str, str]]]:
    """A byte-level-BPE vocabulary small enough to write by hand: characters plus a few merges."""
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    symbols = string.ascii_lowercase + string.digits + ".,'-"
    for symbol in symbols:
        vocab[symbol] = len(vocab)
    for symbol in symbols:
        vocab[symbol + "</w>"] = len(vocab)
    merges = [("c", "a"), ("ca", "r</w>"), ("t", "h"), ("th", "e</w>")]
    for left, right in merges:
        vocab.setdefault(left + right, len(vocab))
    return vocab, merges


def tiny_clip_text_config(vocab_size: int, **overrides):
    from transformers import CLIPTextConfig

    options = dict(
        vocab_size=vocab_size,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=16,
        projection_dim=24,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
    )
    options.update(overrides)
    return CLIPTextConfig(**options)


def save_tiny_clip(folder: Path, seed: int):
    """Write a randomly initialised CLIPTextModelWithProjection + CLIPTokenizer to ``folder``."""
    from transformers import CLIPTextModelWithProjection, CLIPTokenizer

    vocab, merges = tiny_clip_vocab()
    tokenizer = CLIPTokenizer(vocab=vocab, merges=merges)
    torch.manual_seed(seed)
    model = CLIPTextModelWithProjection(tiny_clip_text_config(len(vocab))).eval()
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return model, tokenizer


class SlowLoggingEncoder:
    """Hashing vectors, ``delay`` seconds per caption, each encoded caption appended to ``log``.

    Built by ``mta-cache-text`` from a ``_target_`` node in a subprocess that the test kills:
    the log says what was encoded, the cache's shards what survived. With ``hold_after`` the encoder, once it
    has encoded more than that many captions, logs the batch and then waits forever instead of returning it:
    the process is then certainly still running, with that batch in flight, when the test kills it.
    """

    def __init__(self, log: str, delay: float = 0.0, dim: int = 16, hold_after: int | None = None) -> None:
        from mta_plugin.text import HashingTextEncoder

        self._inner = HashingTextEncoder(dim=dim)
        self.identity = self._inner.identity
        self.dim = dim
        self.batch_invariant = True
        self.log, self.delay, self.hold_after = log, delay, hold_after
        self.encoded = 0

    def encode(self, captions):
        import time

        time.sleep(self.delay * len(captions))
        out = self._inner.encode(captions)
        with open(self.log, "a", encoding="utf-8") as handle:
            handle.writelines(caption.replace("\n", " ") + "\n" for caption in captions)
        self.encoded += len(captions)
        while self.hold_after is not None and self.encoded > self.hold_after:
            time.sleep(3600)  # the batch in flight: never returned, until the test kills the process
        return out
