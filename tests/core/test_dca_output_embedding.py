"""DCA's ``output_embedding`` caption projection and how MTA finds the LM's output embedding.

Φ^cap = MLP(LN_H(LN_V(token-mean logits) @ W_out)), with W_out the LM's own ``[V, H]`` output embedding held
by reference (never a parameter, buffer or checkpoint key of the heads) and detached (DCA's gradient reaches
the logits, not W_out through this route).
"""

from __future__ import annotations

import copy
import math
import warnings
from importlib.resources import files

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from torch import nn

from mta_plugin import MTA
from mta_plugin.config import MTAConfig
from mta_plugin.core import optimizer_param_groups
from mta_plugin.errors import MTAConfigError, MTAWarning, ShapeError
from mta_plugin.heads import DCAHead, WeightRef, attention_entropy
from mta_plugin.objectives.dca import resolve_output_embedding
from mta_plugin.text import HashingTextEncoder
from tests.core._stacks import DictStack, HFStack, make_step_inputs, mta_config

transformers = pytest.importorskip("transformers")


def _np_layer_norm(x: np.ndarray) -> np.ndarray:
    mu = x.mean(axis=-1, keepdims=True)
    var = ((x - mu) ** 2).mean(axis=-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-5)


def _attach(stack_cls: type, **overrides) -> tuple[nn.Module, MTA]:
    torch.manual_seed(0)
    model = stack_cls()
    return model, MTA.attach(model, mta_config(stack_cls, **overrides), text_encoder=HashingTextEncoder(12))


def _step(model: nn.Module, mta: MTA):
    x, qi, tokens, mask, captions = make_step_inputs()
    with mta.step():
        model.forward_train(x, qi, tokens)
        return mta.compute(captions=captions, query_index=qi, caption_mask=mask)


def test_caption_input_equals_a_hand_computation_in_numpy():
    torch.manual_seed(0)
    v, h, m = 7, 3, 4
    lm_head = nn.Linear(h, v, bias=False)
    head = DCAHead(4, 3, v, dim=6, num_prompts=3, num_layers=1, caption_projection="output_embedding",
                   output_embedding=WeightRef(lm_head, "weight", "lm_head.weight"))
    feats = torch.randn(m, v) * 5 + 40  # token-mean logits: a large shared offset and scale
    w = lm_head.weight.detach().numpy().astype(np.float64)
    lin = head.cap_proj
    want = _np_layer_norm(_np_layer_norm(feats.numpy().astype(np.float64)) @ w) / np.sqrt(h)  # unit norm
    want = want @ lin.weight.detach().numpy().T.astype(np.float64) + lin.bias.detach().numpy()
    got = head.caption_input(feats)
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-4, atol=1e-5)
    assert lin.weight.shape == (6, h)  # Φ^cap maps the LM width H, not V
    # the loss is CLIP over the pooled vectors built from that input (pooling by hand)
    p = head.prompts.prompts
    p_cap = torch.softmax(torch.from_numpy(want).float() @ p.t(), dim=1) @ p
    torch.testing.assert_close(head.embed_caption(feats), p_cap, atol=1e-5, rtol=1e-4)


def test_gradient_reaches_the_logits_and_not_w_out():
    torch.manual_seed(0)
    lm_head = nn.Linear(5, 40, bias=False)
    head = DCAHead(4, 3, 40, dim=8, num_prompts=4, caption_projection="output_embedding",
                   output_embedding=WeightRef(lm_head))
    assert all(p is not lm_head.weight for p in head.parameters())
    assert not any(t.shape == lm_head.weight.shape for t in head.state_dict().values())
    logits = torch.randn(6, 40, requires_grad=True)
    head(torch.randn(6, 4), torch.randn(6, 3), logits).loss.backward()
    assert logits.grad is not None and float(logits.grad.abs().sum()) > 0
    assert lm_head.weight.grad is None


def test_weight_is_read_at_every_forward_and_checked():
    lm_head = nn.Linear(5, 40, bias=False)
    head = DCAHead(4, 3, 40, dim=8, num_prompts=4, caption_projection="output_embedding",
                   output_embedding=WeightRef(lm_head, "weight", "lm.lm_head.weight"))
    feats = torch.randn(3, 40)
    before = head.caption_input(feats)
    with torch.no_grad():
        lm_head.weight.mul_(-1.0)  # x @ (−W) = −(x @ W): the layer norm over H flips the sign of its output
    lin = head.cap_proj[0]
    assert not torch.allclose(head.caption_input(feats), before)
    lm_head.double()  # a dtype move after building: the head reads the new tensor (and casts around it)
    assert head._w_out().dtype == torch.float64 and head.caption_input(feats).dtype == lin.weight.dtype
    lm_head.weight = nn.Parameter(torch.randn(41, 5))
    with pytest.raises(ShapeError, match="lm.lm_head.weight"):
        head.caption_input(feats)
    with pytest.raises(MTAConfigError, match="output_embedding"):
        DCAHead(4, 3, 40, dim=8, caption_projection="output_embedding")


def test_attention_entropy_is_ln_n_uniform_and_zero_collapsed():
    assert attention_entropy(torch.full((3, 16), 1 / 16)).item() == pytest.approx(math.log(16))
    assert attention_entropy(torch.eye(4)).item() == pytest.approx(0.0, abs=1e-9)
    head = DCAHead(4, 3, 40, dim=8, num_prompts=4)
    with torch.no_grad():
        head.prompts.prompts.zero_()  # every score 0: uniform attention over the 4 prompts
    out = head(torch.randn(5, 4), torch.randn(5, 3), torch.randn(5, 40))
    assert out.attention_entropy.item() == pytest.approx(math.log(4), abs=1e-6)
    assert not out.attention_entropy.requires_grad


def test_auto_finds_the_reference_stacks_lm_head_with_the_default_tap():
    from mta_plugin.reference import build_reference_stack

    root = nn.Module()
    root.stack = build_reference_stack("demo", caption_corpus=["a car is parked .", "a bus is moving ."])
    raw = OmegaConf.to_container(OmegaConf.load(str(files("mta_plugin.conf") / "mta" / "default.yaml")), resolve=True)
    dca = MTAConfig.from_dict(raw).dca
    assert dca.caption_projection == "auto" and dca.output_embedding is None
    llm = root.stack.caption_head.llm  # PEFT-wrapped Llama; the default caption tap's module
    vocab = llm.get_base_model().lm_head.weight.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", MTAWarning)
        ref = resolve_output_embedding(root, dca, vocab)
    assert ref() is llm.get_base_model().lm_head.weight
    assert ref.path.startswith("stack.caption_head.llm.") and ref.path.endswith("lm_head.weight")
    assert root.get_parameter(ref.path) is ref()


def test_auto_on_a_plain_hf_model_and_detach_leaves_the_bare_model():
    torch.manual_seed(0)
    bare_keys = {k: tuple(v.shape) for k, v in HFStack().state_dict().items()}
    with warnings.catch_warnings():
        warnings.simplefilter("error", MTAWarning)
        model, mta = _attach(HFStack)
    dca = mta.heads.dca
    assert dca.caption_projection == "output_embedding"
    assert dca.output_embedding.path == "caption_head.llm.lm_head.weight"
    assert dca._w_out() is model.caption_head.llm.get_output_embeddings().weight
    attached = model.state_dict()
    assert [k for k in attached if k.startswith("mta.") and "output_embedding" in k] == []
    assert {k for k in attached if not k.startswith("mta.")} == set(bare_keys)
    groups = optimizer_param_groups(model, lr=1e-3)
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids))  # W_out once (in the model's group), never again for the heads
    out = _step(model, mta)
    assert set(out.metrics) >= {"dca_top1", "dca_attention_entropy"}
    out.loss.backward()
    assert model.caption_head.llm.lm_head.weight.grad is not None  # through the logits ô, which DCA trains
    mta.detach()
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == bare_keys
    clone = copy.deepcopy(model)  # a deep copy maps the reference to the copy's lm_head
    mta.reattach()
    copied = copy.deepcopy(model)
    assert copied.mta.dca._w_out() is copied.caption_head.llm.lm_head.weight
    assert clone.state_dict().keys() == bare_keys.keys()


def test_configured_path_wins_and_bad_paths_name_the_key():
    model, mta = _attach(DictStack, dca__output_embedding="caption_head.llm.out.weight")
    assert mta.heads.dca.caption_projection == "output_embedding"
    assert mta.heads.dca._w_out() is model.caption_head.llm.out.weight
    with pytest.raises(MTAConfigError, match=r"mta\.dca\.output_embedding.*caption_head\.llm\.nope\.weight"):
        _attach(DictStack, dca__output_embedding="caption_head.llm.nope.weight")
    with pytest.raises(MTAConfigError, match=r"mta\.dca\.output_embedding.*caption_head\.box_proj\.weight.*V = "):
        _attach(DictStack, dca__output_embedding="caption_head.box_proj.weight")  # [16, 10]: not [VOCAB, H]
    with pytest.raises(MTAConfigError, match=r"mta\.dca\.output_embedding"):
        _attach(DictStack, dca__caption_projection="output_embedding")  # TinyLM has no get_output_embeddings
    with pytest.raises(MTAConfigError, match=r"mta\.dca\.output_embedding.*low_rank"):
        _attach(DictStack, dca__caption_projection="low_rank", dca__output_embedding="caption_head.llm.out.weight")
    with pytest.raises(MTAConfigError, match="caption_projection"):
        _attach(DictStack, dca__caption_projection="random")
    assert not hasattr(DictStack(), "mta")


def test_fallback_warns_once_and_low_rank_is_silent():
    with pytest.warns(MTAWarning) as record:
        model, mta = _attach(DictStack)
        _step(model, mta)
        _step(model, mta)
    mine = [w for w in record if "mta.dca.output_embedding" in str(w.message)]
    assert len(mine) == 1 and "low_rank" in str(mine[0].message)
    assert mta.heads.dca.caption_projection == "low_rank"
    with warnings.catch_warnings():
        warnings.simplefilter("error", MTAWarning)
        _, quiet = _attach(DictStack, dca__caption_projection="low_rank")
    assert quiet.heads.dca.caption_projection == "low_rank"
