"""The caption-mask convention: positions whose logits predict a caption token."""

from __future__ import annotations

import warnings

import pytest
import torch
from transformers import GPT2Config, GPT2LMHeadModel

from mta_plugin import MTA, caption_mask_from_labels
from mta_plugin.errors import MTAWarning, ShapeError
from mta_plugin.text import HashingTextEncoder as HashTextEncoder
from tests.core._stacks import DictStack, make_step_inputs, mta_config


def test_mask_from_labels_selects_the_positions_of_hugging_faces_own_loss():
    torch.manual_seed(0)
    lm = GPT2LMHeadModel(GPT2Config(vocab_size=30, n_embd=16, n_layer=1, n_head=2, n_positions=16)).eval()
    ids = torch.randint(0, 30, (3, 7))
    labels = ids.clone()
    labels[:, :2] = -100  # a prompt that is not supervised
    labels[1, 5:] = -100  # padding
    out = lm(input_ids=ids, labels=labels)
    mask = caption_mask_from_labels(labels)
    assert not mask[:, -1].any()
    targets = torch.roll(ids, -1, dims=1)  # logits at t predict the token at t + 1
    mine = torch.nn.functional.cross_entropy(out.logits[mask], targets[mask])
    torch.testing.assert_close(mine, out.loss)  # the very positions HF's loss averages over
    assert mask.tolist()[1] == [False, True, True, True, False, False, False]


def test_mask_from_labels_refuses_floats():
    with pytest.raises(ShapeError, match="labels"):
        caption_mask_from_labels(torch.zeros(2, 3))


def _compute(mask_fn) -> list[warnings.WarningMessage]:
    torch.manual_seed(0)
    model = DictStack()
    mta = MTA.attach(model, mta_config(DictStack), text_encoder=HashTextEncoder(12))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for seed in range(2):
            x, qi, tokens, mask, captions = make_step_inputs(seed=seed)
            with mta.step():
                model.forward_train(x, qi, tokens)
                mta.compute(captions=captions, query_index=qi, caption_mask=mask_fn(mask))
    return [w for w in caught if issubclass(w.category, MTAWarning) and "last logits position" in str(w.message)]


def test_a_mask_shifted_one_position_right_warns_once():
    def shifted(mask: torch.Tensor) -> torch.Tensor:
        out = torch.zeros_like(mask)
        out[:, 1:] = mask[:, :-1]
        out[:, -1] = True  # the positions *of* the tokens, up to the end of every row
        return out

    assert len(_compute(shifted)) == 1
    assert _compute(lambda mask: mask) == []
