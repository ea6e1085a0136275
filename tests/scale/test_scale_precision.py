"""bf16 autocast training with MTA on CPU, and how the heads treat a bf16 tap output.

* ``Trainer(precision="bf16-mixed")``: the taps see bf16 outputs (autocast is really on), the alignment losses
  are finite fp32, the heads' parameters and gradients stay fp32, and the gradients reach the heads, the
  Q-Former blocks 1..ℓ and the detector.
* dtype handling: a head given bf16 inputs inside an autocast region computes exactly what it computes on the
  same values in fp32 outside autocast (it casts to its parameter dtype and disables autocast), and the
  gradient flows back to the bf16 tap output in bf16.
* fidelity: the heads' gradient of one bf16-autocast step is close to the fp32 step's on the same weights and
  batch (before the heads disabled autocast, DCA's gradient under bf16 was rounding noise: relative error > 1).
"""

from __future__ import annotations

import lightning.pytorch as pl
import pytest
import torch
from torch import nn

from mta_plugin import MTA, MTACallback
from mta_plugin.heads import BLAHead, DCAHead
from mta_plugin.text import HashingTextEncoder
from tests.scale._scale_helpers import (
    ResumableLoader,
    ToyLit,
    ToyScenes,
    ToyStack,
    collate_toy,
    toy_losses,
    toy_mta_config,
    toy_sample,
)

BF16 = torch.bfloat16


class RecordingLit(ToyLit):
    """ToyLit that records the dtype of every tap's capture and the autocast state in each step."""

    def mta_loss(self, *args, **kwargs):
        # read the captures before MTA.compute, which releases them once the heads have read them
        self._tap_dtypes = {f"dtype_{t.name}": str(t.get().dtype) for t in self.mta_controller.taps}
        return super().mta_loss(*args, **kwargs)

    def training_step(self, batch, batch_idx):
        loss = super().training_step(batch, batch_idx)
        self.history[-1].update(self._tap_dtypes, loss_dtype=str(loss.dtype), autocast=torch.is_autocast_enabled("cpu"))
        return loss


class GradRecorder(pl.Callback):
    def __init__(self) -> None:
        self.grads: list[dict[str, torch.Tensor | None]] = []

    def on_before_optimizer_step(self, trainer, pl_module, optimizer) -> None:
        self.grads.append({n: None if p.grad is None else p.grad.detach().clone()
                           for n, p in pl_module.named_parameters()})


def test_bf16_mixed_training_keeps_heads_fp32_and_reaches_them(tmp_path) -> None:
    torch.manual_seed(0)
    model = RecordingLit(lr=0.05)
    grads = GradRecorder()
    trainer = pl.Trainer(max_steps=4, accelerator="cpu", devices=1, precision="bf16-mixed", logger=False,
                         enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                         callbacks=[MTACallback(toy_mta_config(), text_encoder=HashingTextEncoder(dim=12)), grads],
                         default_root_dir=tmp_path)
    trainer.fit(model, ResumableLoader(ToyScenes(8, seed=1), batch_size=2, seed=0))

    assert len(model.history) == 4
    for rec in model.history:
        assert rec["autocast"] and rec["dtype_bla"] == rec["dtype_dca_caption"] == rec["dtype_dca_cls"] == str(BF16)
        assert torch.isfinite(torch.tensor([rec["base"], rec["mta"]])).all(), rec
    assert sum(rec["mta"] > 0 for rec in model.history) >= 3
    heads = dict(model.mta_controller.heads.named_parameters())
    assert heads and all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in heads.values())
    for step, rec in zip(grads.grads, model.history):
        for name in heads:
            g = step[f"mta.{name}"]
            assert g is not None and g.dtype == torch.float32 and torch.isfinite(g).all(), name
        if rec["mta"] == 0.0:  # a step without captioned objects: exact zero gradients
            continue
        # the alignment loss reaches the model too: Q-Former blocks 1..ℓ (ℓ = 2) and the detector
        for name in ("stack.caption_head.visual_blocks.0.lin.weight", "stack.caption_head.visual_blocks.1.lin.weight",
                     "stack.det_head.cls_branches.1.weight"):
            assert step[name] is not None and step[name].abs().sum() > 0, name
    live = [s for s, rec in zip(grads.grads, model.history) if rec["mta"] > 0]
    assert all(s[f"mta.{n}"].abs().sum() > 0 for s in live for n in heads)


def test_heads_cast_bf16_inputs_and_compute_outside_autocast() -> None:
    torch.manual_seed(0)
    bla = BLAHead(in_dim=16, text_dim=12, init="default")  # a zero last layer would send no gradient to `tokens`
    dca = DCAHead(num_classes=10, box_dim=10, caption_dim=24, dim=8, num_prompts=4)
    tokens, target = torch.randn(5, 16).to(BF16).requires_grad_(), torch.randn(5, 12)
    cls, box, cap = (torch.randn(5, n).to(BF16).requires_grad_() for n in (10, 10, 24))
    with torch.autocast("cpu", dtype=BF16):
        got_bla, got_dca = bla(tokens, target).loss, dca(cls, box, cap).loss
    ref_bla = bla(tokens.detach().float(), target).loss
    ref_dca = dca(cls.detach().float(), box.detach().float(), cap.detach().float()).loss
    assert got_bla.dtype == got_dca.dtype == torch.float32
    assert torch.equal(got_bla, ref_bla) and torch.equal(got_dca, ref_dca)
    (got_bla + got_dca).backward()
    for x in (tokens, cls, box, cap):
        assert x.grad is not None and x.grad.dtype == BF16 and x.grad.abs().sum() > 0
    assert all(p.dtype == torch.float32 for p in [*bla.parameters(), *dca.parameters()])


def _head_grads(autocast: bool) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    root = nn.Module()
    root.stack = ToyStack()
    mta = MTA.attach(root, toy_mta_config(), text_encoder=HashingTextEncoder(dim=12))
    batch = collate_toy([toy_sample(i, 1, objects=2) for i in range(4)])
    with mta.step(), torch.autocast("cpu", dtype=BF16, enabled=autocast):
        toy_losses(root.stack, batch)
        out = mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                          caption_mask=batch["caption_mask"], valid=batch["valid"])
    assert out.loss.dtype == torch.float32 and torch.isfinite(out.loss)
    out.loss.backward()
    return {n: p.grad for n, p in mta.heads.named_parameters()}


@pytest.mark.parametrize("head", ["bla", "dca"])
def test_bf16_head_gradients_match_fp32_step(head: str) -> None:
    fp32, bf16 = _head_grads(False), _head_grads(True)
    ref = torch.cat([g.flatten() for n, g in fp32.items() if n.startswith(head)])
    got = torch.cat([g.flatten() for n, g in bf16.items() if n.startswith(head)])
    rel = float((got - ref).norm() / ref.norm())
    # what remains is the bf16 rounding of the tapped inputs themselves (the model's own precision)
    assert rel < 0.05, rel
