"""Controlled arms on a stack we did not shape: BatchNorm, dropout, a shuffled loader, gradient clipping.

A lift-splat-shoot-like detector (conv + BatchNorm2d + dropout), a Q-Former of linear blocks and a GRU language
model, as a LightningModule with the README's three changes. The probe forward draws random inputs and runs in
training mode (BatchNorm statistics move, dropout draws). Attaching MTA must leave every buffer and every random
stream as it was, and with λ1 = λ2 = 0 the stack must train bitwise as the bare one: same batches (the loader
shuffles from the global stream), same dropout masks, same clipping.
"""

from __future__ import annotations

import random

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

from mta_plugin import MTA, MTACallback, MTAMixin
from mta_plugin.text import HashingTextEncoder

B, Q, M, T, VOCAB, H, CLASSES, BOX = 4, 6, 4, 5, 40, 16, 3, 7
WORDS = ["car", "bus", "cone", "truck", "barrier"]


class LiftDetector(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.cam = nn.Sequential(nn.Conv2d(3, H, 3, padding=1), nn.BatchNorm2d(H), nn.ReLU(), nn.Dropout(0.2))
        self.queries = nn.Parameter(torch.randn(Q, H) * 0.1)
        self.cls_head = nn.Linear(H, CLASSES)
        self.box_head = nn.Linear(H, BOX)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        bev = self.cam(images).mean(dim=(2, 3))  # [B, H]
        q = torch.tanh(self.queries[None] + bev[:, None])
        return {"bev": bev, "cls": self.cls_head(q), "box": self.box_head(q)}


class QFormerGRUCaptioner(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.box_token = nn.Linear(BOX, H)
        self.blocks = nn.ModuleList([nn.Sequential(nn.Linear(H, H), nn.GELU(), nn.Dropout(0.1)) for _ in range(3)])
        self.word = nn.Embedding(VOCAB, H)
        self.lm = nn.GRU(H, H, batch_first=True)
        self.vocab = nn.Linear(H, VOCAB)

    def forward(self, bev: torch.Tensor, boxes: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        x = self.box_token(boxes) + bev
        for block in self.blocks:
            x = x + block(x)
        hidden, _ = self.lm(self.word(tokens), x[None].contiguous())
        return self.vocab(hidden)


class LitLSS(MTAMixin, pl.LightningModule):
    def __init__(self, mta_on: bool) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.det = LiftDetector()
        self.cap = QFormerGRUCaptioner()
        self.mta_on = mta_on

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.det(images)

    def _step(self, images: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, dict]:
        det = self.det(images)
        query = torch.randperm(Q)[:M]  # the stack's own randomness: which queries get captioned
        sample = torch.arange(M) % images.shape[0]
        logits = self.cap(det["bev"][sample], det["box"][sample, query], tokens[:, :-1])
        loss = det["cls"].logsumexp(-1).mean() + det["box"].pow(2).mean()
        loss = loss + nn.functional.cross_entropy(logits.flatten(0, 1), tokens[:, 1:].flatten())
        mask = torch.ones(M, T - 1, dtype=torch.bool)
        captions = [f"a {WORDS[int(t[1]) % 5]} number {int(t[2])}" for t in tokens]
        return loss, {"query_index": torch.stack([sample, query], 1), "caption_mask": mask, "captions": captions}

    def training_step(self, batch, batch_idx):
        images, tokens = batch
        loss, targets = self._step(images, tokens[:M])
        if not self.mta_on:
            return loss
        return loss + self.mta_loss(**targets, batch_size=M)

    def mta_probe_forward(self):
        return self._step(torch.randn(2, 3, 8, 8), torch.randint(0, VOCAB, (M, T)))

    def configure_optimizers(self):
        if self.mta_on:
            return torch.optim.AdamW(self.mta_optimizer_param_groups(lr=1e-2), lr=1e-2)
        return torch.optim.AdamW(self.parameters(), lr=1e-2)


CONFIG = {  # every width inferred by the probe
    "bla": {"tap": "cap.blocks.{layer_index}", "layer": 2},
    "dca": {"cls_tap": "det|['cls']", "box_tap": "det|['box']", "caption_tap": "cap", "dim": 8, "num_prompts": 4},
}


def _loader() -> DataLoader:
    g = torch.Generator().manual_seed(7)
    data = TensorDataset(torch.randn(24, 3, 8, 8, generator=g), torch.randint(0, VOCAB, (24, T), generator=g))
    return DataLoader(data, batch_size=B, shuffle=True)  # the sampler draws its order from the global stream


def _fit(tmp_path, model, callbacks) -> None:
    pl.seed_everything(3)
    trainer = pl.Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, gradient_clip_val=0.05,
                         callbacks=callbacks, default_root_dir=tmp_path)
    trainer.fit(model, _loader())


def _weights(weight: float) -> dict:
    return {"bla": {**CONFIG["bla"], "weight": weight}, "dca": {**CONFIG["dca"], "weight": weight}}


def _stack_state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model.state_dict().items() if not k.startswith("mta.")}


def test_attach_with_a_probe_leaves_every_buffer_and_random_stream_as_it_was():
    model = LitLSS(mta_on=True)
    model.train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    torch.manual_seed(11)
    random.seed(11)
    np.random.seed(11)
    states = torch.get_rng_state(), random.getstate(), np.random.get_state()[1].copy()
    mta = MTA.attach(model, CONFIG, text_encoder=HashingTextEncoder(dim=8), probe=model.mta_probe_forward)
    assert mta.heads.dca.caption_dim == VOCAB  # the probe ran and inferred the widths
    assert torch.equal(torch.get_rng_state(), states[0])
    assert random.getstate() == states[1] and np.array_equal(np.random.get_state()[1], states[2])
    after = _stack_state(model)
    assert sorted(after) == sorted(before)
    moved = [k for k in before if not torch.equal(before[k], after[k])]
    assert not moved, moved
    assert int(model.det.cam[1].num_batches_tracked) == 0 and model.training


def test_heads_initialise_from_mta_seed_not_from_the_global_stream():
    def heads(global_seed: int, mta_seed: int) -> dict[str, torch.Tensor]:
        model = LitLSS(mta_on=True)
        torch.manual_seed(global_seed)
        mta = MTA.attach(model, {**CONFIG, "seed": mta_seed}, text_encoder=HashingTextEncoder(dim=8),
                         probe=model.mta_probe_forward)
        return mta.heads.state_dict()

    a, b, c = heads(0, 5), heads(1, 5), heads(0, 6)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point() and a[k].numel() > 1)


@pytest.mark.parametrize("weight", [0.0])
def test_zero_weight_mta_trains_a_batchnorm_dropout_stack_bitwise_as_the_bare_one(tmp_path, weight):
    bare = LitLSS(mta_on=False)
    _fit(tmp_path / "bare", bare, [])
    zero = LitLSS(mta_on=True)
    _fit(tmp_path / "zero", zero, [MTACallback(_weights(weight), text_encoder=HashingTextEncoder(dim=8))])
    want, got = _stack_state(bare), _stack_state(zero)
    assert sorted(want) == sorted(got)
    differ = [k for k in want if not torch.equal(want[k], got[k])]
    assert not differ, f"{len(differ)} of {len(want)} tensors differ, e.g. {differ[:3]}"
    # the check can fail: with MTA's weights the stack moves
    on = LitLSS(mta_on=True)
    _fit(tmp_path / "on", on, [MTACallback(_weights(1.0), text_encoder=HashingTextEncoder(dim=8))])
    assert any(not torch.equal(want[k], v) for k, v in _stack_state(on).items())


class _ExtraDraw(pl.Callback):
    """One extra draw from the global torch stream before every step: what the tests below must be able to see."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        torch.rand(())


def test_disabled_mta_trains_a_batchnorm_dropout_stack_bitwise_as_the_bare_one(tmp_path):
    """``mta.enabled: false`` with the callback given, ``mta_loss`` called every step and the optimizer built from
    ``mta_optimizer_param_groups``: the same shuffled batches, dropout masks and weights as the bare stack."""
    bare = LitLSS(mta_on=False)
    _fit(tmp_path / "bare", bare, [])
    off = LitLSS(mta_on=True)
    _fit(tmp_path / "off", off, [MTACallback({**CONFIG, "enabled": False})])
    assert not hasattr(off, "mta") and not any(m._forward_hooks for m in off.modules())
    want, got = bare.state_dict(), off.state_dict()
    assert list(want) == list(got)
    differ = [k for k in want if not torch.equal(want[k], got[k])]
    assert not differ, f"{len(differ)} of {len(want)} tensors differ, e.g. {differ[:3]}"
    # the check can fail: one extra draw from the global stream per step moves the masks and the order
    drawn = LitLSS(mta_on=False)
    _fit(tmp_path / "drawn", drawn, [_ExtraDraw()])
    assert any(not torch.equal(want[k], v) for k, v in drawn.state_dict().items())


class RecordingLit(LitLSS):
    """Records the gradients just before and just after Lightning's clipping."""

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None):
        self.pre = {n: p.grad.clone() for n, p in self.named_parameters() if p.grad is not None}
        super().configure_gradient_clipping(optimizer, gradient_clip_val, gradient_clip_algorithm)
        self.post = {n: p.grad.clone() for n, p in self.named_parameters() if p.grad is not None}


def _clipped(grads: dict[str, torch.Tensor], max_norm: float) -> dict[str, torch.Tensor]:
    """Hand clipping: g · min(1, max_norm / (‖g‖ + 1e-6)) over the given gradients together."""
    total = torch.sqrt(sum(g.double().pow(2).sum() for g in grads.values()))
    scale = min(1.0, max_norm / (float(total) + 1e-6))
    return {n: g * scale for n, g in grads.items()}


def test_lightning_clipping_clips_the_stack_and_the_heads_each_by_its_own_norm(tmp_path):
    model = RecordingLit(mta_on=True)
    pl.seed_everything(3)
    trainer = pl.Trainer(max_steps=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, gradient_clip_val=0.05,
                         callbacks=[MTACallback(_weights(1.0), text_encoder=HashingTextEncoder(dim=8))],
                         default_root_dir=tmp_path)
    trainer.fit(model, _loader())
    heads = {n: g for n, g in model.pre.items() if n.startswith("mta.")}
    stack = {n: g for n, g in model.pre.items() if not n.startswith("mta.")}
    assert heads and stack and float(torch.cat([g.flatten() for g in heads.values()]).norm()) > 0.05
    for part in (stack, heads):
        want = _clipped(part, 0.05)
        for name, grad in want.items():
            torch.testing.assert_close(model.post[name], grad.to(model.post[name].dtype), rtol=1e-5, atol=1e-9)
    # one joint norm would have clipped the stack by another factor: the test tells the two apart
    joint = _clipped(model.pre, 0.05)
    name = next(iter(stack))
    assert not torch.allclose(joint[name], model.post[name], rtol=1e-3)


# --------------------------------------------------------------------- the negative controls of mta.bla.control
def _bla_only(control: str) -> dict:
    return {"bla": {**CONFIG["bla"], "weight": 1.0, "control": control}, "dca": {**CONFIG["dca"], "enabled": False}}


def test_bla_with_the_gradient_stopped_trains_the_stack_bitwise_as_the_bare_one_while_its_head_learns(tmp_path):
    bare = LitLSS(mta_on=False)
    _fit(tmp_path / "bare", bare, [])
    stopped = LitLSS(mta_on=True)
    callback = MTACallback(_bla_only("stop_gradient"), text_encoder=HashingTextEncoder(dim=8))
    _fit(tmp_path / "stopped", stopped, [callback])
    want, got = _stack_state(bare), _stack_state(stopped)
    differ = [k for k in want if not torch.equal(want[k], got[k])]
    assert not differ, f"{len(differ)} of {len(want)} tensors differ, e.g. {differ[:3]}"
    heads = {k: v for k, v in stopped.state_dict().items() if k.startswith("mta.bla.")}
    fresh = LitLSS(mta_on=True)
    untrained = MTA.attach(fresh, {**_bla_only("stop_gradient"), "seed": 0}, text_encoder=HashingTextEncoder(dim=8),
                           probe=fresh.mta_probe_forward).heads.bla.state_dict()
    assert any(not torch.equal(heads["mta.bla." + k], v) for k, v in untrained.items())  # the head did train
    # the check can fail: the same BLA without the control moves the stack
    live = LitLSS(mta_on=True)
    _fit(tmp_path / "live", live, [MTACallback(_bla_only("none"), text_encoder=HashingTextEncoder(dim=8))])
    assert any(not torch.equal(want[k], v) for k, v in _stack_state(live).items())


def test_permuted_targets_align_every_object_with_another_objects_target_each_step():
    model = LitLSS(mta_on=True)
    encoder = HashingTextEncoder(dim=8)
    mta = MTA.attach(model, _bla_only("permuted_targets"), text_encoder=encoder, probe=model.mta_probe_forward)
    seen: list[torch.Tensor] = []
    handle = mta.heads.bla.register_forward_hook(lambda _m, args, _o: seen.append(args[1].detach().clone()))
    images, tokens = next(iter(_loader()))
    used_perms = set()
    for _ in range(4):
        with mta.step():
            _, targets = model._step(images, tokens[:M])
            captions = [f"object {i} {c}" for i, c in enumerate(targets["captions"])]  # M distinct captions
            valid = torch.tensor([True, True, False, True])  # a dropped row must not be a target either
            mta.compute(captions=captions, query_index=targets["query_index"], caption_mask=targets["caption_mask"],
                        valid=valid)
        own = encoder.encode([c for c, v in zip(captions, valid.tolist()) if v])
        used = seen[-1]
        assert used.shape == own.shape
        match = torch.cdist(used.double(), own.double()) < 1e-6  # [row, which target]
        assert bool((match.sum(1) == 1).all()) and bool((match.sum(0) == 1).all())  # a permutation of the kept rows
        assert not bool(match.diagonal().any())  # no object keeps its own target
        used_perms.add(tuple(match.long().argmax(1).tolist()))
    handle.remove()
    assert len(used_perms) > 1  # drawn anew each step
