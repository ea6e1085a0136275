"""Gradient accumulation and activation checkpointing (``torch.utils.checkpoint``) with MTA.

* ``use_reentrant=False``: the Q-Former blocks of the toy stack run under checkpointing, the BLA tap sits on a
  checkpointed block. BLA's gradient reaches blocks 1..ℓ (and no later block), DCA's reaches the detector and the
  captioner, and every gradient equals the non-checkpointed model's within 1e-6 (measured: bitwise). The
  recomputation during backward fires the tap's hook again (early stop off) but never replaces the forward
  capture, the one connected to the loss.
* ``use_reentrant=True``: its first forward runs under ``no_grad``, so a tap inside the checkpoint cannot deliver
  a gradient: :class:`~mta_plugin.errors.TapError` says so (also through Lightning). A tap on a module wrapping a
  reentrant checkpoint (``checkpoint_wrapper`` style) fires outside it: with inputs that require grad it works
  and equals the plain model; with inputs that do not, its output has no graph and MTA warns
  (:class:`~mta_plugin.errors.MTAWarning`) instead of silently training only the head.
* ``accumulate_grad_batches=2`` in Lightning (with and without checkpointing) gives the parameters of a plain
  PyTorch loop that accumulates ``loss / 2`` over two batches per SGD step, within 1e-6.
"""

from __future__ import annotations

import warnings

import lightning.pytorch as pl
import pytest
import torch
from torch import nn
from torch.utils.checkpoint import checkpoint, set_checkpoint_early_stop

from mta_plugin import MTA, MTACallback
from mta_plugin.errors import MTAWarning, TapError
from mta_plugin.text import HashingTextEncoder
from tests.scale._scale_helpers import (
    DIM,
    ToyLit,
    ToyScenes,
    ToyStack,
    collate_toy,
    toy_losses,
    toy_mta_config,
    toy_sample,
)

LAYER, BLOCKS, LR = 2, 3, 0.05


def _attach(checkpointing: str | None) -> tuple[nn.Module, MTA]:
    torch.manual_seed(0)
    root = nn.Module()
    root.stack = ToyStack(checkpointing)
    return root, MTA.attach(root, toy_mta_config(), text_encoder=HashingTextEncoder(dim=12))


def _batch() -> dict:
    return collate_toy([toy_sample(i, seed=1, objects=2) for i in range(3)])


def _part_grads(checkpointing: str | None, part: str) -> dict[str, torch.Tensor | None]:
    """Gradients of the weighted ``bla`` or ``dca`` loss alone (the model's own loss not included)."""
    root, mta = _attach(checkpointing)
    batch = _batch()
    with mta.step():
        toy_losses(root.stack, batch)
        out = mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                          caption_mask=batch["caption_mask"], valid=batch["valid"])
        getattr(out, part).backward()
        capture = mta.taps["bla"]
        assert capture.fired >= 1
    return {n: p.grad for n, p in root.named_parameters()}


def _nonzero(grads: dict[str, torch.Tensor | None], prefix: str) -> bool:
    found = [g for n, g in grads.items() if n.startswith(prefix)]
    return bool(found) and all(g is not None and g.abs().sum() > 0 for g in found)


def _untouched(grads: dict[str, torch.Tensor | None], prefix: str) -> bool:
    found = [g for n, g in grads.items() if n.startswith(prefix)]
    return bool(found) and all(g is None or not g.any() for g in found)


def _max_diff(a: dict[str, torch.Tensor | None], b: dict[str, torch.Tensor | None]) -> float:
    assert list(a) == list(b)
    assert [n for n in a if (a[n] is None) != (b[n] is None)] == []
    return max((a[n] - b[n]).abs().max().item() for n in a if a[n] is not None)


@pytest.mark.parametrize("checkpointing", [None, "non_reentrant"])
def test_bla_and_dca_gradients_reach_intended_parameters_and_match_plain_model(checkpointing) -> None:
    blocks = "stack.caption_head.visual_blocks."
    bla, dca = _part_grads(checkpointing, "bla"), _part_grads(checkpointing, "dca")
    for i in range(BLOCKS):  # BLA: Q-Former blocks 1..ℓ and nothing after ℓ
        assert (_nonzero if i < LAYER else _untouched)(bla, f"{blocks}{i}."), (checkpointing, i)
    # ... nor the LM or the class branches (the box branch feeds the Q-Former's box token, so it may learn)
    assert _untouched(bla, "stack.caption_head.llm.") and _untouched(bla, "stack.det_head.cls_branches.")
    assert _nonzero(bla, "mta.bla.") and _untouched(bla, "mta.dca.")
    # DCA: the detector's last decoder layer branches (ĉ, b̂) and the captioner's LM (ô), the heads
    for prefix in ("stack.det_head.cls_branches.1.", "stack.det_head.reg_branches.1.", "stack.det_head.layers.",
                   "stack.backbone.", "stack.caption_head.llm.out.", f"{blocks}{BLOCKS - 1}.", "mta.dca."):
        assert _nonzero(dca, prefix), (checkpointing, prefix)
    if checkpointing is not None:
        assert _max_diff(bla, _part_grads(None, "bla")) <= 1e-6
        assert _max_diff(dca, _part_grads(None, "dca")) <= 1e-6


def test_recomputation_never_overwrites_the_forward_capture() -> None:
    root, mta = _attach("non_reentrant")
    batch = _batch()
    with mta.step(), set_checkpoint_early_stop(False):  # recompute the whole block, so its hook runs again
        base, _, _ = toy_losses(root.stack, batch)
        tap = mta.taps["bla"]
        forward_capture = tap.value  # read before MTA.compute, which releases the capture once the head read it
        assert (tap.fired, tap.fired_without_grad) == (1, 0) and forward_capture.grad_fn is not None
        out = mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                          caption_mask=batch["caption_mask"], valid=batch["valid"])
        (base + out.loss).backward()
        assert tap.fired == 2, "the recomputation during backward did not run the hook (test would be vacuous)"
        assert tap.recomputed == 1 and tap.calls == 1 and tap.value is None  # the recomputation captured nothing
    ref_root, ref_mta = _attach(None)
    with ref_mta.step():
        ref_base, _, _ = toy_losses(ref_root.stack, batch)
        ref = ref_mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                              caption_mask=batch["caption_mask"], valid=batch["valid"])
        (ref_base + ref.loss).backward()
    assert _max_diff({n: p.grad for n, p in root.named_parameters()},
                     {n: p.grad for n, p in ref_root.named_parameters()}) <= 1e-6


def test_reentrant_checkpoint_around_the_tap_raises_a_clear_tap_error() -> None:
    root, mta = _attach("reentrant")
    batch = _batch()
    with mta.step():
        toy_losses(root.stack, batch)
        with pytest.raises(TapError, match=r"`bla` on `stack.caption_head.visual_blocks.1` fired only with grad "
                                           r"disabled.*use_reentrant=False"):
            mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                        caption_mask=batch["caption_mask"], valid=batch["valid"])


class ReentrantWrapper(nn.Module):
    """A ``checkpoint_wrapper``-style module: the wrapped block runs under reentrant checkpointing."""

    def __init__(self, block: nn.Module) -> None:
        super().__init__()
        self.block = block

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return checkpoint(self.block, x, use_reentrant=True)


class BlockStack(nn.Module):
    """A frozen embedding (or a trainable projection) into three Q-Former-like blocks."""

    def __init__(self, wrap: bool, frozen_input: bool) -> None:
        super().__init__()
        self.inp = nn.Linear(DIM, DIM).requires_grad_(not frozen_input)
        blocks = [nn.Sequential(nn.Linear(DIM, DIM), nn.Tanh()) for _ in range(BLOCKS)]
        self.blocks = nn.ModuleList(ReentrantWrapper(b) if wrap else b for b in blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.inp(x)
        for block in self.blocks:
            h = block(h)
        return h


def _wrapper_run(wrap: bool, frozen_input: bool) -> tuple[dict[str, torch.Tensor | None], list[str]]:
    """One BLA step on :class:`BlockStack` tapping block 1; the gradients and the MTA warnings it gave."""
    torch.manual_seed(0)
    root = BlockStack(wrap, frozen_input)
    cfg = {"bla": {"tap": "blocks.{layer_index}", "layer": 1, "in_dim": DIM, "init": "default"},
           "dca": {"enabled": False}}
    mta = MTA.attach(root, cfg, text_encoder=HashingTextEncoder(dim=4))
    x = torch.randn(5, DIM, generator=torch.Generator().manual_seed(1))
    with mta.step(), warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        root(x)
        mta.compute(captions=[f"caption {i}" for i in range(5)]).loss.backward()
    grads = {n.replace("block.", ""): p.grad for n, p in root.named_parameters() if p.requires_grad}
    return grads, [str(w.message) for w in record if issubclass(w.category, MTAWarning)]


def test_reentrant_wrapper_tap_works_with_grad_inputs_and_warns_without() -> None:
    wrapped, warned = _wrapper_run(wrap=True, frozen_input=False)
    plain, _ = _wrapper_run(wrap=False, frozen_input=False)
    assert _max_diff(wrapped, plain) <= 1e-6 and _nonzero(wrapped, "blocks.0.") and warned == []
    # frozen input: the reentrant checkpoint's output has no graph; block 1 cannot learn from BLA, and MTA says so
    wrapped, record = _wrapper_run(wrap=True, frozen_input=True)
    plain, _ = _wrapper_run(wrap=False, frozen_input=True)
    assert _nonzero(plain, "blocks.0.") and wrapped["blocks.0.0.weight"] is None
    assert _wrapper_run(wrap=False, frozen_input=True)[1] == []  # a frozen input alone: block 1 still learns
    (warning,) = record
    assert "Tap `bla` on `blocks.0`" in warning and "use_reentrant" in warning


class InitRecorder(pl.Callback):
    def on_fit_start(self, trainer, pl_module) -> None:
        self.start = {k: v.detach().clone() for k, v in pl_module.state_dict().items()}


def _lightning_accumulate(checkpointing: str | None, data: ToyScenes) -> tuple[dict, dict]:
    torch.manual_seed(0)
    model, init = ToyLit(lr=LR, checkpointing=checkpointing), InitRecorder()
    trainer = pl.Trainer(max_epochs=1, accumulate_grad_batches=2, accelerator="cpu", devices=1, logger=False,
                         enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                         callbacks=[MTACallback(toy_mta_config(), text_encoder=HashingTextEncoder(dim=12)), init])
    trainer.fit(model, torch.utils.data.DataLoader(data, batch_size=2, collate_fn=collate_toy))
    assert trainer.global_step == len(data) // 4  # optimizer steps
    return init.start, {k: v.detach().clone() for k, v in model.state_dict().items()}


def _plain_accumulate(start: dict, data: ToyScenes) -> dict:
    """The same training as a plain loop: ``(loss / 2).backward()`` twice, then one SGD step."""
    root, mta = _attach(None)
    root.load_state_dict(start, strict=True)
    opt = torch.optim.SGD(root.parameters(), lr=LR)
    for i, batch in enumerate(torch.utils.data.DataLoader(data, batch_size=2, collate_fn=collate_toy)):
        with mta.step():
            base, _, _ = toy_losses(root.stack, batch)
            out = mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                              caption_mask=batch["caption_mask"], valid=batch["valid"])
            ((base + out.loss) / 2).backward()
        if i % 2 == 1:
            opt.step()
            opt.zero_grad()
    return {k: v.detach().clone() for k, v in root.state_dict().items()}


@pytest.mark.parametrize("checkpointing", [None, "non_reentrant"])
def test_lightning_gradient_accumulation_equals_plain_accumulating_loop(checkpointing) -> None:
    data = ToyScenes(8, seed=2)
    start, end = _lightning_accumulate(checkpointing, data)
    expected = _plain_accumulate(start, data)
    assert list(end) == list(expected)
    diff = max((end[k] - expected[k]).abs().max().item() for k in end)
    assert diff <= 1e-6, diff
    moved = [k for k in end if not torch.equal(end[k], start[k])]
    assert {"mta.dca.prompts.prompts", "mta.bla.proj.0.weight", "stack.caption_head.visual_blocks.0.lin.weight",
            "stack.det_head.cls_branches.1.weight"} <= set(moved)


def test_lightning_with_reentrant_checkpointing_around_the_tap_fails_clearly() -> None:
    model = ToyLit(checkpointing="reentrant")
    trainer = pl.Trainer(max_steps=1, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False,
                         callbacks=[MTACallback(toy_mta_config(), text_encoder=HashingTextEncoder(dim=12))])
    data = ToyScenes(4, seed=0, empty=[])
    loader = torch.utils.data.DataLoader(data, batch_size=4, collate_fn=collate_toy)
    with pytest.raises(TapError, match="fired only with grad disabled"):
        trainer.fit(model, loader)
