"""Lightning integration: attach in setup, logging, checkpoints, baseline equality, export."""

from __future__ import annotations

import copy
import csv
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger

from mta_plugin import MTACallback, MTAMixin
from mta_plugin.core import get_mta
from mta_plugin.errors import MTAError
from mta_plugin.lightning.callback import save_inference_checkpoint
from mta_plugin.text import HashingTextEncoder as HashTextEncoder
from tests.core._stacks import DictStack, make_step_inputs, mta_config


class ToyData(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 8

    def __getitem__(self, i: int):
        return i


class LitStack(MTAMixin, pl.LightningModule):
    def __init__(self, lr: float = 1e-2, separate_groups: bool = False) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.stack = DictStack()
        self.lr = lr
        self.separate_groups = separate_groups
        self.example_input_array = make_step_inputs()[0]

    def forward(self, x):
        return self.stack(x)

    def training_step(self, batch, batch_idx):
        x, qi, tokens, mask, captions = make_step_inputs(seed=self.global_step % 3)
        out, cap = self.stack.forward_train(x, qi, tokens)
        logits = cap[0]
        det = out["all_cls_scores"][-1].pow(2).mean()
        lm = torch.nn.functional.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]), tokens.reshape(-1))
        base = det + lm
        self.log("train/base", base, batch_size=len(captions))
        return base + self.mta_loss(captions=captions, query_index=qi, caption_mask=mask, batch_size=len(captions))

    def validation_step(self, batch, batch_idx):
        self.log("val/score", self(make_step_inputs()[0])["all_cls_scores"].mean(), batch_size=1)

    def configure_optimizers(self):
        if self.separate_groups:
            return torch.optim.SGD(self.mta_optimizer_param_groups(lr=self.lr), lr=self.lr)
        return torch.optim.SGD(self.parameters(), lr=self.lr)


def _cfg(**kw):
    cfg = mta_config(DictStack)
    cfg["stack_prefix"] = None
    cfg.pop("stack_prefix")
    for section in ("bla", "dca"):
        for key in ("tap", "cls_tap", "box_tap", "caption_tap"):
            value = cfg[section].get(key)
            if isinstance(value, str):
                cfg[section][key] = "stack." + value
            elif isinstance(value, dict):
                cfg[section][key] = {**value, "module": "stack." + value["module"]}
    cfg.update(kw)
    return cfg


def _trainer(tmp_path: Path, callbacks, steps: int = 6, **kw) -> pl.Trainer:
    return pl.Trainer(
        default_root_dir=tmp_path,
        max_steps=steps,
        accelerator="cpu",
        devices=1,
        logger=CSVLogger(tmp_path),
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=callbacks,
        log_every_n_steps=1,
        limit_val_batches=1,
        num_sanity_val_steps=0,
        deterministic=True,
        **kw,
    )


def _loader():
    return torch.utils.data.DataLoader(ToyData(), batch_size=1)


def _read_metrics(trainer: pl.Trainer) -> list[dict[str, str]]:
    with open(Path(trainer.logger.log_dir) / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_fit_attaches_in_setup_logs_and_loss_falls(tmp_path):
    model = LitStack()
    cb = MTACallback(_cfg(), text_encoder=HashTextEncoder(12))
    trainer = _trainer(tmp_path, [cb], steps=20)
    trainer.fit(model, _loader(), _loader())
    rows = [r for r in _read_metrics(trainer) if r.get("train/mta/loss_step")]
    keys = set(rows[0])
    for key in (
        "train/mta/bla_step",
        "train/mta/dca_step",
        "train/mta/loss_step",
        "train/mta/dca_top1_step",
        "train/mta/bla_cosine_step",
    ):
        assert key in keys
    losses = [float(r["train/mta/loss_step"]) for r in rows]
    assert sum(losses[-4:]) / 4 < sum(losses[:4]) / 4
    # the optimizer trained the heads (they are in its param groups)
    opt_ids = {id(p) for g in trainer.optimizers[0].param_groups for p in g["params"]}
    assert all(id(p) in opt_ids for p in model.mta.parameters())
    # idempotent across stages: validate runs setup again without a second set of hooks
    hooks = sum(len(m._forward_hooks) for m in model.modules())
    trainer.validate(model, _loader(), verbose=False)
    assert sum(len(m._forward_hooks) for m in model.modules()) == hooks
    # taps are disarmed outside training steps: nothing captured is kept
    assert all(t.value is None for t in get_mta(model).taps)


def test_separate_param_group_with_its_own_lr(tmp_path):
    model = LitStack(separate_groups=True)
    trainer = _trainer(tmp_path, [MTACallback(_cfg(lr=0.5), text_encoder=HashTextEncoder(12))], steps=1)
    trainer.fit(model, _loader())
    groups = trainer.optimizers[0].param_groups
    assert [g.get("name") for g in groups] == [None, "mta"] and groups[1]["lr"] == 0.5
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in model.mta.parameters()}


def test_optimizer_missing_heads_is_reported(tmp_path):
    class Cached(LitStack):
        def __init__(self):
            super().__init__()
            self.frozen_params = list(self.parameters())  # taken before MTA attaches

        def configure_optimizers(self):
            return torch.optim.SGD(self.frozen_params, lr=0.1)

    with pytest.raises(MTAError, match="mta_optimizer_param_groups"):
        _trainer(tmp_path, [MTACallback(_cfg(), text_encoder=HashTextEncoder(12))], steps=1).fit(Cached(), _loader())


def test_disabled_is_the_exact_baseline(tmp_path):
    base = LitStack()
    _trainer(tmp_path / "a", [], steps=5).fit(base, _loader())
    off = LitStack()
    _trainer(tmp_path / "b", [MTACallback({"enabled": False})], steps=5).fit(off, _loader())
    assert not hasattr(off, "mta") and not any(m._forward_hooks for m in off.modules())
    want, got = base.state_dict(), off.state_dict()
    assert list(want) == list(got)
    for k, v in want.items():
        assert torch.equal(v, got[k]), k


def test_checkpoint_resume_and_inference_checkpoint(tmp_path):
    cfg = _cfg()
    model = LitStack()
    trainer = _trainer(tmp_path / "run", [MTACallback(cfg, text_encoder=HashTextEncoder(12))], steps=4)
    trainer.fit(model, _loader())
    ckpt = tmp_path / "full.ckpt"
    trainer.save_checkpoint(ckpt)
    state = torch.load(ckpt, weights_only=False)
    assert any(k.startswith("mta.") for k in state["state_dict"])
    assert state["callbacks"]["MTACallback"]["stats"]["steps"] == 4
    # resume: heads, prompts and temperature come back exactly
    resumed = LitStack()
    cb = MTACallback(cfg, text_encoder=HashTextEncoder(12))
    t2 = _trainer(tmp_path / "resume", [cb], steps=4)
    t2.fit(resumed, _loader(), ckpt_path=ckpt)  # max_steps already reached: restores, runs no step
    for k, v in model.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    assert get_mta(resumed).stats["steps"] == 4
    # inference checkpoint: no MTA key, strict load into the bare module
    path = save_inference_checkpoint(model, tmp_path / "infer.ckpt")
    payload = torch.load(path, weights_only=True)
    assert not any(k.startswith("mta.") for k in payload["state_dict"])
    bare = LitStack()
    bare.load_state_dict(payload["state_dict"], strict=True)
    x = make_step_inputs()[0]
    model.eval(), bare.eval()
    assert torch.equal(model(x)["all_cls_scores"], bare(x)["all_cls_scores"])


def test_resume_continues_exactly(tmp_path):
    cfg = _cfg()
    straight = LitStack()
    _trainer(tmp_path / "s", [MTACallback(cfg, text_encoder=HashTextEncoder(12))], steps=6).fit(straight, _loader())
    first = LitStack()
    t1 = _trainer(tmp_path / "f", [MTACallback(cfg, text_encoder=HashTextEncoder(12))], steps=3)
    t1.fit(first, _loader())
    t1.save_checkpoint(tmp_path / "mid.ckpt")
    second = LitStack()
    t2 = _trainer(tmp_path / "g", [MTACallback(cfg, text_encoder=HashTextEncoder(12))], steps=6)
    t2.fit(second, _loader(), ckpt_path=tmp_path / "mid.ckpt")
    want, got = straight.state_dict(), second.state_dict()
    assert list(got) == list(want) and any(k.startswith("mta.") for k in want)
    differ = [k for k, v in want.items() if not torch.equal(got[k], v)]
    assert not differ, f"{len(differ)} of {len(want)} tensors differ, e.g. {differ[:3]}"
    # not trivial: the second half of the run moved the stack and the heads
    mid = torch.load(tmp_path / "mid.ckpt", weights_only=False)["state_dict"]
    moved = [k for k in want if not torch.equal(mid[k], want[k])]
    assert any(k.startswith("stack.") for k in moved) and any(k.startswith("mta.") for k in moved)


def _onnx_outputs(path: Path, x: torch.Tensor) -> list:
    """Run an ONNX file on ``x`` with onnx's own reference evaluator (and onnxruntime as well when installed)."""
    from onnx.reference import ReferenceEvaluator

    feeds = {"input": x.numpy()}
    runs = [ReferenceEvaluator(str(path)).run(None, feeds)]
    try:
        import onnxruntime
    except ImportError:
        return runs
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return [*runs, session.run(None, feeds)]


def test_to_onnx_exports_the_bare_model(tmp_path):
    pytest.importorskip("onnx")
    import numpy as np
    import onnx
    from onnx import numpy_helper

    model = LitStack()
    trainer = _trainer(tmp_path, [MTACallback(_cfg(), text_encoder=HashTextEncoder(12))], steps=1)
    trainer.fit(model, _loader())
    bare = copy.deepcopy(model)
    get_mta(bare).remove()
    x = make_step_inputs()[0]
    names = {"input_names": ["input"], "dynamo": False}
    model.to_onnx(tmp_path / "with.onnx", x, **names)
    bare.to_onnx(tmp_path / "bare.onnx", x, **names)
    a, b = onnx.load(tmp_path / "with.onnx"), onnx.load(tmp_path / "bare.onnx")
    assert [n.op_type for n in a.graph.node] == [n.op_type for n in b.graph.node]
    weights = {i.name: numpy_helper.to_array(i) for i in a.graph.initializer}
    bare_weights = {i.name: numpy_helper.to_array(i) for i in b.graph.initializer}
    assert sorted(weights) == sorted(bare_weights) and not any(k.startswith("mta.") for k in weights)
    assert all(np.array_equal(weights[k], bare_weights[k]) for k in weights)
    # by outputs: both files on the same input give the same numbers, and those of the bare model run eagerly
    model.eval(), bare.eval()
    with torch.no_grad():
        eager = bare(x)
    ours, theirs = _onnx_outputs(tmp_path / "with.onnx", x), _onnx_outputs(tmp_path / "bare.onnx", x)
    assert len(ours[0]) == len(eager) == 3  # bev_embed, all_cls_scores, all_bbox_preds
    for mine, bare_run in zip(ours, theirs):
        for got, want, ref in zip(mine, bare_run, eager.values()):
            assert np.array_equal(got, want)
            np.testing.assert_allclose(got, ref.numpy(), rtol=1e-5, atol=1e-6)
    assert model.mta is get_mta(model).heads  # restored after export


class BatchSensitiveEncoder(HashTextEncoder):
    """Hashing vectors plus a tiny shift that depends on the batch, like padding in a transformer."""

    def __init__(self) -> None:
        super().__init__(12)
        self.calls: list[list[str]] = []

    def encode(self, captions):
        self.calls.append(list(captions))
        return super().encode(captions) + 1e-6 * len(captions)


def _step_captions() -> list[list[str]]:
    return [make_step_inputs(seed=s)[4] for s in range(3)]


def test_warm_cold_or_no_cache_give_the_same_targets_even_with_a_batch_sensitive_encoder(tmp_path):
    from mta_plugin.text.targets import TextTargets

    steps = _step_captions()
    every = [c for step in steps for c in step]
    warmed = []
    for name, order in (("a", every), ("b", list(reversed(every)))):
        targets = TextTargets(BatchSensitiveEncoder(), str(tmp_path / name))
        assert targets.warm(order, progress=False) == len(set(every))
        assert targets.warm(order, progress=False) == 0  # nothing left to encode
        warmed.append(torch.cat([targets(step) for step in steps]))
    assert torch.equal(warmed[0], warmed[1])
    # Encoding on the fly in each step (other batches) gives the same bits: each caption is encoded alone.
    lazy = TextTargets(BatchSensitiveEncoder(), str(tmp_path / "lazy"))
    assert torch.equal(torch.cat([lazy(step) for step in steps]), warmed[0])
    memory_only = TextTargets(BatchSensitiveEncoder())
    assert torch.equal(torch.cat([memory_only(step) for step in steps]), warmed[0])
    assert TextTargets(BatchSensitiveEncoder()).warm(every, progress=False) == 0  # no cache directory


def test_callback_warms_the_cache_before_the_first_step(tmp_path):
    encoder = BatchSensitiveEncoder()
    every = [c for step in _step_captions() for c in step]
    cb = MTACallback(_cfg(text_cache_dir=str(tmp_path / "cache")), text_encoder=encoder,
                     warm_captions=lambda: every)
    trainer = _trainer(tmp_path, [cb], steps=4)
    trainer.fit(LitStack(), _loader(), _loader())
    # one sorted pass over the distinct captions at setup, each caption alone (the encoder is
    # batch-sensitive); training steps found everything cached
    assert encoder.calls == [[c] for c in sorted(set(every))]


class _CaptionedData(pl.LightningDataModule):
    def __init__(self, captions: list[str] | None) -> None:
        super().__init__()
        if captions is not None:
            self.all_captions = lambda split="train": list(captions) if split == "train" else []

    def train_dataloader(self):
        return _loader()


@pytest.mark.parametrize("lists_captions", [True, False])
def test_callback_warms_the_cache_from_the_trainers_datamodule(tmp_path, lists_captions):
    encoder = BatchSensitiveEncoder()
    every = [c for step in _step_captions() for c in step]
    cb = MTACallback(_cfg(text_cache_dir=str(tmp_path / "cache")), text_encoder=encoder,
                     warm_captions_from_datamodule=True)
    _trainer(tmp_path, [cb], steps=4).fit(LitStack(), datamodule=_CaptionedData(every if lists_captions else None))
    warmed = [[c] for c in sorted(set(every))]
    # listed: one sorted pass at setup; not listed: nothing warmed, the steps encode their captions (still alone)
    assert (encoder.calls == warmed) is lists_captions
    assert sorted(encoder.calls) == warmed


def test_callback_takes_one_source_of_warm_captions():
    with pytest.raises(MTAError, match="both `warm_captions` and `warm_captions_from_datamodule=True`"):
        MTACallback(_cfg(), warm_captions=["a car"], warm_captions_from_datamodule=True)
