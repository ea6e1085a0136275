"""Optimisation on one tiny batch: losses fall and the caption mask is aligned with the tokens."""

from __future__ import annotations

import torch

from tests.reference._reference_helpers import SMALL_HW, make_batch, tiny_model


def _optimiser(model, lr=3e-3):
    return torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr, weight_decay=0.0)


def _step(model, opt, batch):
    out = model.forward_train(batch)
    loss = out.losses["loss_det"] + out.losses["loss_lm"]
    opt.zero_grad()
    loss.backward()
    opt.step()
    return out


def test_a_few_steps_make_loss_det_and_loss_lm_fall():
    batch = make_batch(2, (3, 2), **SMALL_HW, seed=4)
    model = tiny_model(batch, caption_sampling="first").train()
    opt = _optimiser(model)
    history = [_step(model, opt, batch).losses for _ in range(20)]
    first, last = history[0], history[-1]
    assert last["loss_det"].item() < 0.7 * first["loss_det"].item()
    assert last["loss_lm"].item() < 0.7 * first["loss_lm"].item()
    assert last["loss_cls"].item() < first["loss_cls"].item()
    assert last["loss_bbox"].item() < first["loss_bbox"].item()


def test_caption_mask_is_aligned_with_the_caption_tokens_after_overfitting():
    batch = make_batch(1, (3,), **SMALL_HW, seed=5)
    model = tiny_model(batch, caption_sampling="first").train()
    opt = _optimiser(model)
    for _ in range(60):
        out = _step(model, opt, batch)
    with torch.no_grad():
        out = model.forward_train(batch)
    tok = model.tokenizer
    t = out.caption_targets
    argmax = out.llm_output.logits.argmax(-1)
    select = t["caption_mask"] & t["valid"][:, None]
    assert int(t["valid"].sum()) == 3
    assert torch.equal(argmax[select], t["target_ids"][select])
    for r in torch.nonzero(t["valid"]).flatten().tolist():
        predicted = argmax[r][t["caption_mask"][r]].tolist()
        # independent of target_ids: the tokenizer's ids of the GT caption, then </s>
        caption = batch["gt_captions"][0][int(t["gt_index"][r])]
        assert predicted == tok(caption, add_special_tokens=False).input_ids + [tok.eos_token_id]
        assert tok.decode(predicted[:-1]) == caption.lower()
        # shifting the mask by one position breaks the match: the alignment is not trivial
        shifted = torch.roll(t["caption_mask"][r], shifts=-1)
        assert argmax[r][shifted].tolist() != predicted
