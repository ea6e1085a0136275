"""HFCLIPTextEncoder: a tiny random CLIP saved to disk and loaded back through from_pretrained."""

from __future__ import annotations

import socket

import pytest
import torch
import torch.nn.functional as F

from mta_plugin.errors import MTAConfigError, MTAError, MTAWarning
from mta_plugin.text import HFCLIPTextEncoder, TextEncoder
from tests.text._text_helpers import save_tiny_clip, tiny_clip_text_config, tiny_clip_vocab

CAPTIONS = ["a red car", "the car is parked", "a bus 2 m ahead."]


def _reference(model, tokenizer, captions, max_length=16):
    batch = tokenizer(
        captions, padding=True, truncation=True, max_length=max_length, return_tensors="pt"
    )
    with torch.no_grad():
        return model(**batch).text_embeds


def test_round_trip_matches_the_saved_model(tiny_clip, monkeypatch):
    folder, model, tokenizer = tiny_clip
    attempts = []
    monkeypatch.setattr(socket.socket, "connect", lambda self, address: attempts.append(address))
    encoder = HFCLIPTextEncoder(folder)
    monkeypatch.undo()
    assert attempts == []
    assert isinstance(encoder, TextEncoder)
    assert encoder.dim == 24 and encoder.max_length == 16
    assert encoder.identity.startswith(f"hf-clip:{folder.name}:")
    assert encoder.identity.endswith(":l2:max16")

    out = encoder.encode(CAPTIONS)
    assert out.shape == (3, 24) and out.dtype == torch.float32
    expected = F.normalize(_reference(model, tokenizer, CAPTIONS), dim=1)
    torch.testing.assert_close(out, expected, atol=1e-6, rtol=1e-5)

    raw = HFCLIPTextEncoder(folder, normalize=False, batch_size=1)
    torch.testing.assert_close(raw.encode(CAPTIONS), _reference(model, tokenizer, CAPTIONS))
    assert raw.identity != encoder.identity


def test_identity_follows_the_weights(tiny_clip, tmp_path):
    folder, _, _ = tiny_clip
    assert HFCLIPTextEncoder(folder).identity == HFCLIPTextEncoder(folder).identity
    other = tmp_path / folder.name
    save_tiny_clip(other, seed=1)
    assert HFCLIPTextEncoder(other).identity != HFCLIPTextEncoder(folder).identity


def test_full_clip_checkpoint_uses_its_text_tower(tmp_path):
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    vocab, merges = tiny_clip_vocab()
    text = tiny_clip_text_config(len(vocab)).to_dict()
    vision = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                  num_attention_heads=2, image_size=8, patch_size=4)
    torch.manual_seed(3)
    clip = CLIPModel(CLIPConfig(text_config=text, vision_config=vision, projection_dim=20)).eval()
    clip.save_pretrained(tmp_path)
    tokenizer = CLIPTokenizer(vocab=vocab, merges=merges)
    tokenizer.save_pretrained(tmp_path)

    encoder = HFCLIPTextEncoder(tmp_path, normalize=False)
    assert encoder.dim == 20
    batch = tokenizer(CAPTIONS, padding=True, return_tensors="pt")
    with torch.no_grad():
        features = clip.get_text_features(**batch)
    features = features if isinstance(features, torch.Tensor) else features.pooler_output
    torch.testing.assert_close(encoder.encode(CAPTIONS), features, atol=1e-6, rtol=1e-5)


def test_checkpoint_without_projection_is_rejected(tmp_path):
    from transformers import CLIPTextModel, CLIPTokenizer

    vocab, merges = tiny_clip_vocab()
    CLIPTextModel(tiny_clip_text_config(len(vocab))).save_pretrained(tmp_path)
    CLIPTokenizer(vocab=vocab, merges=merges).save_pretrained(tmp_path)
    with pytest.raises(MTAConfigError, match="missing weights: 'text_projection.weight'"):
        HFCLIPTextEncoder(tmp_path)


def test_long_captions_are_truncated_with_a_warning_or_rejected(tiny_clip):
    folder, model, tokenizer = tiny_clip
    long = "the car " * 20
    encoder = HFCLIPTextEncoder(folder)
    with pytest.warns(MTAWarning, match="1 of 2 captions exceed `max_length`=16"):
        out = encoder.encode([long, "a car"])
    expected = F.normalize(_reference(model, tokenizer, [long, "a car"]), dim=1)
    torch.testing.assert_close(out, expected, atol=1e-6, rtol=1e-5)
    shorter = HFCLIPTextEncoder(folder, max_length=8)
    assert shorter.identity.endswith(":max8")
    with pytest.warns(MTAWarning):
        shorter.encode(["the car is parked near a bus"])
    strict = HFCLIPTextEncoder(folder, truncate=False)
    with pytest.raises(MTAError, match="at most 16 tokens"):
        strict.encode([long])


def test_frozen_and_outside_module_trees(tiny_clip):
    folder, _, _ = tiny_clip
    encoder = HFCLIPTextEncoder(folder)
    assert not any(p.requires_grad for p in encoder._model.parameters())
    assert not encoder._model.training
    with torch.enable_grad():
        assert not encoder.encode(CAPTIONS).requires_grad
    holder = torch.nn.Module()
    holder.text_encoder = encoder
    assert holder.state_dict() == {}


def test_bad_sources_and_arguments(tiny_clip, tmp_path):
    folder, _, _ = tiny_clip
    with pytest.raises(MTAConfigError, match="Expected `name_or_path`"):
        HFCLIPTextEncoder(tmp_path / "missing")
    with pytest.raises(MTAConfigError, match=r"`max_length` to be an int in \[3, 16\]"):
        HFCLIPTextEncoder(folder, max_length=77)
    with pytest.raises(MTAConfigError, match="`batch_size`"):
        HFCLIPTextEncoder(folder, batch_size=0)
