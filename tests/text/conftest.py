"""Shared fixtures of the text-encoder tests: MiniLM loaded once, a tiny CLIP on disk."""

from __future__ import annotations

import socket

import pytest

from tests.text._text_helpers import save_tiny_clip


@pytest.fixture(scope="session")
def no_network_attempts():
    """Connection attempts recorded while the fixtures below load models (must stay empty)."""
    return []


@pytest.fixture(scope="session")
def minilm(no_network_attempts):
    """The packaged MiniLM encoder, loaded once per session with every socket refused."""
    from mta_plugin.text import MiniLMTextEncoder

    def refuse(self, address):
        no_network_attempts.append(address)
        raise OSError("network access is disabled in the text tests")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(socket.socket, "connect", refuse)
        encoder = MiniLMTextEncoder().load()
    return encoder


@pytest.fixture(scope="session")
def tiny_clip(tmp_path_factory):
    """(folder, in-memory reference model, reference tokenizer) of a tiny saved CLIP text tower."""
    folder = tmp_path_factory.mktemp("tiny_clip")
    model, tokenizer = save_tiny_clip(folder, seed=0)
    return folder, model, tokenizer
