"""The MTA controller on three differently shaped stacks: gradients, errors, detach/export equality."""

from __future__ import annotations

import copy

import pytest
import torch

from mta_plugin import MTA, compare_to_bare, export_program, inference_state_dict
from mta_plugin.core import get_mta
from mta_plugin.errors import MTAConfigError, MTAError, NonFiniteLossError, ShapeError, TapError
from mta_plugin.export import graph_signature
from mta_plugin.text import HashingTextEncoder as HashTextEncoder
from tests.core._stacks import BOX_DIM, NUM_CLASSES, VOCAB, DictStack, HFStack, TupleStack, make_step_inputs, mta_config

STACKS = [DictStack, TupleStack, HFStack]


def _attach(stack_cls, **overrides):
    torch.manual_seed(0)
    model = stack_cls()
    bare = copy.deepcopy(model)
    mta = MTA.attach(model, mta_config(stack_cls, **overrides), text_encoder=HashTextEncoder(12))
    return model, bare, mta


def _step(model, mta, seed=0, **compute_kwargs):
    x, qi, tokens, mask, captions = make_step_inputs(seed=seed)
    with mta.step():
        model.forward_train(x, qi, tokens)
        kwargs = {"captions": captions, "query_index": qi, "caption_mask": mask}
        kwargs.update(compute_kwargs)
        return mta.compute(**kwargs)


@pytest.mark.parametrize("stack_cls", STACKS)
def test_detach_restores_the_bare_model_and_export_is_identical(stack_cls):
    model, bare, mta = _attach(stack_cls)
    assert set(inference_state_dict(model)) == set(bare.state_dict())
    assert any(k.startswith("mta.") for k in model.state_dict())
    x = make_step_inputs()[0]
    report = compare_to_bare(model, bare, (x,))
    assert report.ok, report
    assert report.max_abs_diff == 0.0
    # after export the plugin is back: same hooks, same heads
    assert mta.attached and model.mta is mta.heads and mta.taps.num_hooks() == len(mta.taps.taps)
    # and the bare model loads the inference state dict strictly
    fresh = copy.deepcopy(bare)
    fresh.load_state_dict(inference_state_dict(model), strict=True)


@pytest.mark.parametrize("stack_cls", STACKS)
def test_export_while_attached_without_detach_would_differ(stack_cls):
    """Guards the test above: the hooked model's own export does contain the heads' parameters."""
    model, bare, mta = _attach(stack_cls)
    x = make_step_inputs()[0]
    hooked = torch.export.export(model.eval(), (x,), strict=False)
    assert len(hooked.state_dict) > len(export_program(bare, (x,)).state_dict)
    assert graph_signature(export_program(model, (x,))) == graph_signature(export_program(bare, (x,)))


@pytest.mark.parametrize("stack_cls", STACKS)
def test_dca_gradients_reach_detector_and_captioner(stack_cls):
    model, _, mta = _attach(stack_cls, bla={"enabled": False})
    out = _step(model, mta)
    assert out.bla is None and out.dca is not None
    out.dca.backward()
    det = model.det_head
    assert det.cls_branches[-1].weight.grad.abs().sum() > 0
    assert det.reg_branches[-1].weight.grad.abs().sum() > 0
    lm_out = model.caption_head.llm.lm_head if stack_cls is HFStack else model.caption_head.llm.out
    assert lm_out.weight.grad.abs().sum() > 0
    for name, p in mta.heads.named_parameters():
        assert p.grad is not None, name


@pytest.mark.parametrize("layer", [1, 2, 4])
def test_bla_gradients_reach_qformer_blocks_up_to_layer_only(layer):
    # init=default: the default zero last layer of Φ^Q sends no gradient into the stack at step 0 (by design)
    model, _, mta = _attach(DictStack, layer=layer, dca={"enabled": False}, bla__init="default")
    out = _step(model, mta)
    out.bla.backward()
    for i, block in enumerate(model.caption_head.visual_blocks):
        grads = [p.grad for p in block.parameters() if p.requires_grad]
        reached = any(g is not None and g.abs().sum() > 0 for g in grads)
        assert reached == (i < layer), (i, layer)
    assert model.caption_head.llm.out.weight.grad is None


def test_weights_and_total():
    model, _, mta = _attach(DictStack, bla__weight=0.5, dca__weight=0.25)
    out = _step(model, mta)
    torch.testing.assert_close(out.loss, 0.5 * out.bla + 0.25 * out.dca)
    assert set(out.metrics) == {"bla_cosine", "dca_top1", "dca_attention_entropy"}


def test_valid_mask_drops_rows():
    model, _, mta = _attach(DictStack, bla__init="default")  # a zero Φ^Q gives mean ||T||² = 1 on any rows
    full = _step(model, mta)
    valid = torch.tensor([True, True, False, True])
    part = _step(model, mta, valid=valid)
    assert part.num_objects == 3 and full.num_objects == 4
    assert part.bla.item() != pytest.approx(full.bla.item())


def test_empty_step_gives_connected_zero():
    model, _, mta = _attach(DictStack)
    out = _step(model, mta, valid=torch.zeros(4, dtype=torch.bool))
    assert out.loss.item() == 0.0 and out.num_objects == 0
    out.loss.backward()
    assert all(p.grad is not None for p in mta.heads.parameters())


def test_attach_is_idempotent_and_validates_before_touching():
    model, _, mta = _attach(DictStack)
    hooks = mta.taps.num_hooks()
    again = MTA.attach(model, mta_config(DictStack))
    assert again is mta and mta.taps.num_hooks() == hooks
    fresh = DictStack()
    cfg = mta_config(DictStack)
    cfg["dca"]["caption_tap"] = "caption_head.lm|[0]"
    with pytest.raises(TapError, match="caption_head.llm"):
        MTA.attach(fresh, cfg, text_encoder=HashTextEncoder(4))
    assert not hasattr(fresh, "mta") and get_mta(fresh) is None
    assert all(not m._forward_hooks for m in fresh.modules())


def test_errors_name_the_thing_at_fault():
    model, _, mta = _attach(DictStack)
    x, qi, tokens, mask, captions = make_step_inputs()
    with mta.step():
        model.forward_train(x, qi, tokens)
        with pytest.raises(ShapeError, match="captions=3"):
            mta.compute(captions=captions[:3], query_index=qi, caption_mask=mask)
        with pytest.raises(ShapeError, match=r"query_index\[:, 1\]"):
            mta.compute(captions=captions, query_index=qi + torch.tensor([0, 100]), caption_mask=mask)
    with pytest.raises(MTAConfigError, match="Unknown key"):
        MTA.attach(DictStack(), {"bla": {"tapp": "x"}})
    cfg = mta_config(DictStack)
    cfg["bla"]["tap"] = {"module": "caption_head.visual_blocks.{layer_index}", "select": ""}
    model2 = DictStack()
    mta2 = MTA.attach(model2, cfg, text_encoder=HashTextEncoder(12))
    with mta2.step():
        model2.forward_train(x, qi, tokens)
        with pytest.raises(ShapeError, match=r"HINT: select the object token"):
            mta2.compute(captions=captions, query_index=qi, caption_mask=mask)


def test_missing_dimensions_are_inferred_by_probe_or_reported():
    cfg = mta_config(DictStack)
    for key in ("num_classes", "box_dim", "caption_dim"):
        cfg["dca"].pop(key)
    cfg["bla"].pop("in_dim")
    with pytest.raises(MTAConfigError, match="Cannot infer head dimensions"):
        MTA.attach(DictStack(), cfg, text_encoder=HashTextEncoder(4))
    model = DictStack()
    x, qi, tokens, _, _ = make_step_inputs()
    mta = MTA.attach(model, cfg, text_encoder=HashTextEncoder(4), probe=lambda: model.forward_train(x, qi, tokens))
    assert mta.heads.bla.in_dim == DictStack.dim
    assert (mta.heads.dca.num_classes, mta.heads.dca.box_dim, mta.heads.dca.caption_dim) == (
        NUM_CLASSES,
        BOX_DIM,
        VOCAB,
    )


def test_nonfinite_policy():
    model, _, mta = _attach(DictStack)
    x, qi, tokens, mask, captions = make_step_inputs()
    bad = torch.full((4, 12), float("nan"))
    with mta.step():
        model.forward_train(x, qi, tokens)
        with pytest.raises(NonFiniteLossError, match="on_nonfinite"):
            mta.compute(text_embeddings=bad, query_index=qi, caption_mask=mask)
    model2, _, mta2 = _attach(DictStack, on_nonfinite="skip")
    with mta2.step():
        model2.forward_train(x, qi, tokens)
        out = mta2.compute(text_embeddings=bad, query_index=qi, caption_mask=mask)
    assert out.skipped and out.loss.item() == 0.0 and mta2.stats["skipped_nonfinite"] == 1


def test_attach_after_compile_is_refused():
    model = DictStack()
    model.compile()
    with pytest.raises(MTAError, match="before `torch.compile`"):
        MTA.attach(model, mta_config(DictStack), text_encoder=HashTextEncoder(4))


def test_heads_learn_to_align():
    """A few optimiser steps on the heads alone lower both losses (a sanity check that they train)."""
    model, _, mta = _attach(DictStack)
    opt = torch.optim.Adam(mta.heads.parameters(), lr=1e-2)
    first = None
    for _ in range(30):
        out = _step(model, mta)
        opt.zero_grad()
        (out.bla + out.dca).backward()
        opt.step()
        first = first if first is not None else (out.bla.item(), out.dca.item())
    assert out.bla.item() < first[0] and out.dca.item() < first[1]
