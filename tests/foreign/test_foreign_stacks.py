"""Foreign stacks: what the README promises, on stacks the plugin has never seen.

For each stack: training with the alignment losses logged, export identical to the bare model
(``compare_to_bare``), strict loading of the inference state_dict, MTA off bitwise equal to the bare
training, and resume equal to the straight run. Stack A trains with a plain PyTorch loop, B and C
with Lightning.
"""

from __future__ import annotations

import copy
import csv
import math
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger

from mta_plugin import MTA, MTACallback, compare_to_bare, get_mta, inference_state_dict
from mta_plugin.core import optimizer_param_groups
from mta_plugin.errors import TapError
from mta_plugin.text import HashingTextEncoder
from tests.foreign._foreign_stacks import (
    CONFIG_A,
    CONFIG_B,
    CONFIG_C,
    ComposedLit,
    LitHolder,
    M,
    TupleGPT2Stack,
    step_inputs,
)

STEPS = 4
LR = 3e-3


def _encoder() -> HashingTextEncoder:
    return HashingTextEncoder(dim=12)


def _assert_same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


# ------------------------------------------------------------------------- stack A: plain PyTorch loop


def _plain_run(steps: range, model: TupleGPT2Stack, opt: torch.optim.Optimizer, mta: MTA | None) -> list[dict]:
    """The README's plain loop: ``with mta.step():`` around the forward, the alignment loss added."""
    logged = []
    for step in steps:
        batch = step_inputs(step, model.classes, model.box_dim)
        if mta is None:
            loss = model.train_forward(batch)
        else:
            with mta.step():
                loss = model.train_forward(batch)
                out = mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                                  caption_mask=batch["caption_mask"])
            loss = loss + out.loss
            logged.append({"loss": out.loss.item(), "bla": out.bla.item(), "dca": out.dca.item(),
                           "num_objects": out.num_objects})
        opt.zero_grad()
        loss.backward()
        opt.step()
    return logged


def _stack_a(mta_on: bool = True):
    torch.manual_seed(0)
    model = TupleGPT2Stack()
    mta = MTA.attach(model, CONFIG_A, text_encoder=_encoder()) if mta_on else None
    opt = torch.optim.AdamW(optimizer_param_groups(model, lr=LR), lr=LR)  # built after attach
    return model, mta, opt


def test_stack_a_tuple_gpt2_plain_loop_trains_exports_loads_and_resumes(tmp_path):
    torch.manual_seed(0)
    bare = TupleGPT2Stack()
    model, mta, opt = _stack_a()
    logged = _plain_run(range(STEPS), model, opt, mta)
    assert len(logged) == STEPS and all(math.isfinite(v["loss"]) and v["num_objects"] == M for v in logged)
    assert all(v["bla"] > 0 and v["dca"] > 0 for v in logged) and mta.stats["steps"] == STEPS
    # strict loading of the inference state_dict, then export identity against that bare model
    bare.load_state_dict(inference_state_dict(model), strict=True)
    x = step_inputs(0, model.classes, model.box_dim)["x"]
    report = compare_to_bare(model, bare, (x,))
    assert report.ok, report.summary
    assert mta.attached and model.mta is mta.heads
    # resume: 2 steps, save model + optimizer + controller counters, rebuild, 2 more steps == 4 straight steps
    first, first_mta, first_opt = _stack_a()
    _plain_run(range(2), first, first_opt, first_mta)
    path = tmp_path / "plain.pt"
    torch.save({"model": first.state_dict(), "optimizer": first_opt.state_dict(), "mta": first_mta.state_dict()},
               path)
    resumed, resumed_mta, resumed_opt = _stack_a()
    state = torch.load(path, weights_only=True)
    resumed.load_state_dict(state["model"], strict=True)
    resumed_opt.load_state_dict(state["optimizer"])
    resumed_mta.load_state_dict(state["mta"])
    _plain_run(range(2, STEPS), resumed, resumed_opt, resumed_mta)
    _assert_same_state(resumed, model)
    assert resumed_mta.state_dict() == mta.state_dict()


def test_stack_a_mta_off_is_bitwise_the_bare_training():
    off, _, off_opt = _stack_a(mta_on=False)  # the plugin's optimizer helper, no controller
    _plain_run(range(STEPS), off, off_opt, None)
    torch.manual_seed(0)
    bare = TupleGPT2Stack()
    bare_opt = torch.optim.AdamW(bare.parameters(), lr=LR)
    _plain_run(range(STEPS), bare, bare_opt, None)
    _assert_same_state(off, bare)


# ------------------------------------------------------------------------- stacks B and C: Lightning


class Steps(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 16

    def __getitem__(self, i: int) -> int:
        return i


def _fit(tmp_path: Path, module: pl.LightningModule, callbacks: list, steps: int, ckpt: Path | None = None):
    trainer = pl.Trainer(default_root_dir=tmp_path, max_steps=steps, accelerator="cpu", devices=1,
                         logger=CSVLogger(tmp_path), log_every_n_steps=1, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, callbacks=callbacks,
                         deterministic=True)
    trainer.fit(module, torch.utils.data.DataLoader(Steps()), ckpt_path=ckpt)
    return trainer


def _logged(trainer: pl.Trainer) -> list[dict[str, str]]:
    with open(Path(trainer.logger.log_dir) / "metrics.csv") as f:
        return [r for r in csv.DictReader(f) if r.get("train/mta/loss_step")]


def _inner(module: pl.LightningModule) -> torch.nn.Module:
    return module.net if isinstance(module, LitHolder) else module


LIGHTNING = [pytest.param(LitHolder, CONFIG_B, id="B-dataclass-bn-blip2-opt"),
             pytest.param(ComposedLit, CONFIG_C, id="C-modeloutput-bert-gru-composed")]


@pytest.mark.parametrize(("cls", "config"), LIGHTNING)
def test_lightning_stack_trains_logs_exports_loads_and_resumes(tmp_path, cls, config):
    model = cls()
    bare = cls(mta_on=False)  # the same weights (same seed), never attached
    trainer = _fit(tmp_path / "straight", model, [MTACallback(config, text_encoder=_encoder())], STEPS)
    rows = _logged(trainer)
    assert len(rows) == STEPS
    for key in ("loss", "bla", "dca", "bla_cosine", "dca_top1", "num_objects", "dca_empty_rows"):
        assert all(math.isfinite(float(r[f"train/mta/{key}_step"])) for r in rows), key
    assert {float(r["train/mta/num_objects_step"]) for r in rows} == {float(M)}
    # strict loading of the inference state_dict (BatchNorm running stats included), export identity
    bare.load_state_dict(inference_state_dict(model), strict=True)
    x = step_inputs(0, 1, 1)["x"]
    report = compare_to_bare(model, bare, (x,))
    assert report.ok, report.summary
    assert get_mta(model).attached  # export restored hooks and heads
    assert any(k.startswith("mta.") for k in model.state_dict())
    # resume from a mid-run checkpoint: bitwise the straight run
    half = cls()
    t_half = _fit(tmp_path / "half", half, [MTACallback(config, text_encoder=_encoder())], 2)
    t_half.save_checkpoint(tmp_path / "mid.ckpt")
    resumed = cls()
    _fit(tmp_path / "resumed", resumed, [MTACallback(config, text_encoder=_encoder())], STEPS, tmp_path / "mid.ckpt")
    _assert_same_state(resumed, model)
    assert get_mta(resumed).state_dict() == get_mta(model).state_dict()


@pytest.mark.parametrize(("cls", "config"), LIGHTNING)
def test_lightning_stack_mta_off_is_bitwise_the_bare_training(tmp_path, cls, config):
    off = cls()  # the README's optimizer line and the mta_loss call, with MTA disabled
    _fit(tmp_path / "off", off, [MTACallback({**copy.deepcopy(config), "enabled": False})], STEPS)
    bare = cls(mta_on=False, readme_optimizer=False)  # the user's training: AdamW(self.parameters(), lr)
    _fit(tmp_path / "bare", bare, [], STEPS)
    assert not hasattr(off, "mta") and not any(m._forward_hooks for m in off.modules())
    _assert_same_state(_inner(off), _inner(bare))


def test_stack_c_shared_head_without_a_call_policy_is_refused():
    """Stack C's prediction head runs twice per step: without `call: last` the tap refuses to guess."""
    config = copy.deepcopy(CONFIG_C)
    for key in ("cls_tap", "box_tap"):
        config["dca"][key].pop("call")
    model = ComposedLit()
    mta = MTA.attach(model, config, text_encoder=_encoder())
    batch = step_inputs(0, model.classes, model.box_dim)
    qi = batch["query_index"]
    with mta.step():
        det = model.rpn(batch["x"])
        model.describer(batch["x"][qi[:, 0]], det.box_regression[qi[:, 0], qi[:, 1]], batch["tokens"])
        with pytest.raises(TapError, match=r"`rpn.predict` \(tap `dca_cls`\) to run once.*ran 2 times"):
            mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                        caption_mask=batch["caption_mask"])
