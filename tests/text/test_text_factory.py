"""build_text_encoder: kind nodes, Hydra `_target_` nodes, pass-through, and config mistakes."""

from __future__ import annotations

import json

import pytest
import torch
from omegaconf import OmegaConf

from mta_plugin.errors import MTAConfigError
from mta_plugin.text import (
    ENCODER_KINDS,
    HashingTextEncoder,
    HFCLIPTextEncoder,
    MiniLMTextEncoder,
    PrecomputedTextEmbeddings,
    build_text_encoder,
)


def test_kinds_build_their_classes(tmp_path, tiny_clip, minilm):
    assert sorted(ENCODER_KINDS) == ["hashing", "hf_clip", "minilm", "precomputed"]
    hashing = build_text_encoder({"kind": "hashing", "dim": 8, "seed": 2})
    assert isinstance(hashing, HashingTextEncoder) and hashing.identity == "hashing:dim8:seed2:l2"

    folder, _, _ = tiny_clip
    clip = build_text_encoder(OmegaConf.create({"kind": "hf_clip", "name_or_path": str(folder)}))
    assert isinstance(clip, HFCLIPTextEncoder)
    assert clip.identity == HFCLIPTextEncoder(folder).identity

    table = tmp_path / "table.npy"
    import numpy as np

    np.save(table, np.eye(2, dtype=np.float32))
    (tmp_path / "captions.json").write_text(json.dumps(["a", "b"]))
    precomputed = build_text_encoder({"kind": "precomputed", "path": str(table)})
    assert isinstance(precomputed, PrecomputedTextEmbeddings)
    assert torch.equal(precomputed.encode(["b"]), torch.tensor([[0.0, 1.0]]))

    default = build_text_encoder(None)
    assert isinstance(default, MiniLMTextEncoder) and default.identity == minilm.identity
    raw = build_text_encoder({"kind": "minilm", "normalize": False})
    assert raw.identity.endswith(":raw:max256")


def test_hydra_target_nodes_and_ready_objects():
    node = OmegaConf.create({"_target_": "mta_plugin.text.HashingTextEncoder", "dim": 4})
    assert build_text_encoder(node).identity == "hashing:dim4:seed0:l2"
    ready = HashingTextEncoder(dim=3)
    assert build_text_encoder(ready) is ready
    with pytest.raises(MTAConfigError, match="to build a TextEncoder.*got Linear"):
        build_text_encoder({"_target_": "torch.nn.Linear", "in_features": 1, "out_features": 1})


def test_config_mistakes_are_named():
    kinds = r"one of \['hashing', 'hf_clip', 'minilm', 'precomputed'\], got 'clip'"
    with pytest.raises(MTAConfigError, match=kinds):
        build_text_encoder({"kind": "clip"})
    with pytest.raises(MTAConfigError, match="got None"):
        build_text_encoder({"dim": 3})
    with pytest.raises(MTAConfigError, match=r"got unknown \['dimension'\]"):
        build_text_encoder({"kind": "hashing", "dimension": 3})
    with pytest.raises(MTAConfigError, match="mapping"):
        build_text_encoder("minilm")
