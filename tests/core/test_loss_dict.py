"""`AlignmentOutput.loss_dict` and `MTA.diagnostics`: the one split every framework logs."""

from __future__ import annotations

import torch

from mta_plugin import MTA
from mta_plugin.text import HashingTextEncoder
from tests.core._stacks import DictStack, make_step_inputs, mta_config


def _compute(text_embeddings=None, **overrides):
    torch.manual_seed(0)
    model = DictStack()
    mta = MTA.attach(model, mta_config(DictStack, **overrides), text_encoder=HashingTextEncoder(12))
    x, qi, tokens, mask, captions = make_step_inputs()
    with mta.step():
        model.forward_train(x, qi, tokens)
        kwargs = {"text_embeddings": text_embeddings} if text_embeddings is not None else {"captions": captions}
        return mta, mta.compute(query_index=qi, caption_mask=mask, **kwargs)


def test_loss_dict_is_weighted_and_sums_to_the_loss():
    mta, out = _compute()
    terms = out.loss_dict()
    assert list(terms) == ["loss_mta_bla", "loss_mta_dca"]
    assert torch.equal(terms["loss_mta_bla"], mta.config.bla.weight * out.bla)
    assert torch.equal(terms["loss_mta_dca"], mta.config.dca.weight * out.dca)
    assert torch.equal(sum(terms.values()), out.loss) and all(t.requires_grad for t in terms.values())
    assert list(out.loss_dict("aux")) == ["aux_bla", "aux_dca"]


def test_loss_dict_leaves_out_a_part_that_is_off_and_keeps_a_zero_weight():
    _, out = _compute(bla__enabled=False)
    assert list(out.loss_dict()) == ["loss_mta_dca"]
    _, out = _compute(dca__weight=0.0)
    term = out.loss_dict()["loss_mta_dca"]
    assert float(term.detach()) == 0.0 and term.requires_grad


def test_skipped_nonfinite_step_gives_the_connected_zero_under_one_key():
    _, out = _compute(text_embeddings=torch.full((4, 12), float("nan")), on_nonfinite="skip")
    terms = out.loss_dict()
    assert list(terms) == ["loss_mta"] and float(terms["loss_mta"].detach()) == 0.0 and terms["loss_mta"].requires_grad


def test_diagnostics_are_detached_and_never_named_loss():
    mta, out = _compute()
    values = mta.diagnostics(out)
    expected = {"bla", "dca", "bla_cosine", "dca_top1", "dca_attention_entropy", "num_objects", "skipped_nonfinite",
                "excluded_captions", "dca_empty_rows", "dca_skipped_steps"}
    assert set(values) == expected
    assert not any("loss" in k for k in values)
    assert not any(isinstance(v, torch.Tensor) and v.requires_grad for v in values.values())
    assert values["num_objects"] == float(out.num_objects)
