"""The gradient monitor: per-term norms and cosine equal hand computations; training is bitwise unchanged."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch
from torch import nn

from mta_plugin import MTACallback
from mta_plugin.cli._validate import _check_mta
from mta_plugin.config import MTAConfig
from mta_plugin.errors import MTAConfigError
from mta_plugin.monitor import GradientMonitor, group_key
from mta_plugin.text import HashingTextEncoder
from tests.core.test_lightning import LitStack, _cfg, _loader, _trainer


class Tiny(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.enc = nn.Sequential(nn.Linear(5, 7), nn.Tanh(), nn.Linear(7, 7))
        self.det = nn.Linear(7, 3)
        self.cap = nn.Linear(7, 4)
        self.frozen = nn.Linear(7, 2)
        self.frozen.requires_grad_(False)


def _losses(model: Tiny, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    h = model.enc(x)
    task = model.det(h).pow(2).mean() + model.cap(h).sin().sum()
    bla = 3.0 * (model.cap(h) - 1).pow(2).sum(1).mean()   # reaches enc and cap
    dca = 0.01 * model.frozen(h).exp().sum()              # reaches enc only (frozen head)
    return task, bla, dca


def _flat(model: nn.Module, names: list[str]) -> torch.Tensor:
    params = dict(model.named_parameters())
    return torch.cat([params[n].grad.double().flatten() if params[n].grad is not None
                      else torch.zeros(params[n].numel(), dtype=torch.float64) for n in names])


def _hand(x: torch.Tensor, names: list[str]) -> dict[str, torch.Tensor]:
    """Each term's gradient from its own backward pass, on a fresh copy of the model."""
    out = {}
    for i, key in enumerate(("task", "bla", "dca")):
        model = Tiny()
        _losses(model, x)[i].backward()
        out[key] = _flat(model, names)
    return out


def _cos(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(a @ b / (a.norm() * b.norm()))


def test_norms_and_cosine_equal_separate_backward_passes():
    x = torch.randn(6, 5, generator=torch.Generator().manual_seed(1))
    model = Tiny()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    monitor = GradientMonitor(model, groups=["enc", "cap", "det"])
    records = []
    for step in range(2):
        opt.zero_grad()
        task, bla, dca = _losses(model, x)
        assert monitor.before_backward(step, {"bla": bla, "dca": dca})
        (task + bla + dca).backward()
        records.append(monitor.after_backward(step, opt))
        if step == 0:
            grads_0 = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
            opt.step()
    # the first step, by hand
    rec = records[0]
    every = [n for n, p in Tiny().named_parameters() if p.requires_grad]
    for group, prefix in (("model", ""), ("enc", "enc."), ("cap", "cap."), ("det", "det.")):
        names = [n for n in every if n.startswith(prefix)]
        hand = _hand(x, names)
        assert rec[f"{group}/grad_task"] == pytest.approx(float(hand["task"].norm()), rel=1e-5, abs=1e-9)
        assert rec[f"{group}/grad_bla"] == pytest.approx(float(hand["bla"].norm()), rel=1e-5, abs=1e-9)
        assert rec[f"{group}/grad_dca"] == pytest.approx(float(hand["dca"].norm()), rel=1e-5, abs=1e-9)
        mta = hand["bla"] + hand["dca"]
        if mta.norm() > 0:
            cos = rec[f"{group}/cos_mta_task"]
            assert -1.0 <= cos <= 1.0
            assert cos == pytest.approx(_cos(mta, hand["task"]), abs=1e-5)
            assert rec[f"{group}/ratio_mta_task"] == pytest.approx(float(mta.norm() / hand["task"].norm()), rel=1e-5)
        else:  # det: no MTA gradient reaches it
            assert math.isnan(rec[f"{group}/cos_mta_task"])
        assert f"{group}/adam_sqrt_v" not in rec  # no optimizer state before the first step
    total = math.sqrt(sum(float(g.double().pow(2).sum()) for g in grads_0.values()))
    assert rec["grad_total_preclip"] == pytest.approx(total, rel=1e-6)
    assert rec["grad_stack_preclip"] == pytest.approx(total, rel=1e-6)  # no heads here
    # the second step: Adam's mean sqrt(v) over the group
    v = [opt.state[p]["exp_avg_sq"] for n, p in model.named_parameters() if n.startswith("enc.")]
    mean = float(sum(t.sqrt().sum() for t in v) / sum(t.numel() for t in v))
    assert records[1]["enc/adam_sqrt_v"] == pytest.approx(mean, rel=1e-6)
    assert list(monitor.history) == records


def test_off_steps_and_accumulation():
    x = torch.randn(6, 5, generator=torch.Generator().manual_seed(2))
    model = Tiny()
    monitor = GradientMonitor(model, every_n_steps=2, groups=["enc"])
    assert not monitor.before_backward(1, {"bla": _losses(model, x)[1]})
    assert monitor.after_backward(1) is None
    # two micro-batches of one optimizer step: the terms add up like .grad, each scaled by 1/2
    for half in (x[:3], x[3:]):
        task, bla, dca = _losses(model, half)
        monitor.before_backward(4, {"bla": bla, "dca": dca}, scale=0.5)
        ((task + bla + dca) * 0.5).backward()
    rec = monitor.after_backward(4)
    names = [n for n, p in model.named_parameters() if n.startswith("enc.")]
    hand = {"task": 0, "bla": 0}
    for half in (x[:3], x[3:]):
        for i, key in ((0, "task"), (1, "bla")):
            m = Tiny()
            (_losses(m, half)[i] * 0.5).backward()
            hand[key] = hand[key] + _flat(m, names)
    assert rec["enc/grad_task"] == pytest.approx(float(hand["task"].norm()), rel=1e-5)
    assert rec["enc/grad_bla"] == pytest.approx(float(hand["bla"].norm()), rel=1e-5)


def test_unknown_group_path_is_named():
    model = Tiny()
    monitor = GradientMonitor(model, groups=["encc"])
    task, bla, _ = _losses(model, torch.randn(2, 5))
    monitor.before_backward(0, {"bla": bla})
    (task + bla).backward()
    with pytest.raises(MTAConfigError, match=r"`encc`.*did you mean `enc`"):
        monitor.after_backward(0)


@pytest.mark.parametrize(
    ("monitor", "match"),
    [({"every_n_step": 1}, "every_n_step"), ({"every_n_steps": -1}, "every_n_steps"),
     ({"depth": 0}, "depth"), ({"groups": "stack"}, "groups"), ({"every_n_steps": True}, "every_n_steps")],
)
def test_bad_monitor_config_names_the_key(monitor, match):
    cfg = {"bla": {"tap": "q.{layer}"}, "dca": {"enabled": False}, "monitor": monitor}
    with pytest.raises(MTAConfigError, match=match):
        MTAConfig.from_dict(cfg)
    with pytest.raises(MTAConfigError, match=match):
        _check_mta(cfg)


def test_group_keys_are_logger_safe():
    assert group_key("stack.caption_head.visual_blocks.0") == "stack.caption_head.visual_blocks.0"
    assert group_key("a[0]|b c") == "a_0__b_c"


def _fit(tmp_path: Path, monitor: dict | None, steps: int = 4, clip: float | None = None) -> tuple[LitStack, Path]:
    model = LitStack()
    cfg = _cfg() if monitor is None else _cfg(monitor=monitor)
    cb = MTACallback(cfg, text_encoder=HashingTextEncoder(12))
    trainer = _trainer(tmp_path, [cb], steps=steps, gradient_clip_val=clip)
    trainer.fit(model, _loader())
    model.monitor_cb = cb
    return model, Path(trainer.logger.log_dir) / "metrics.csv"


def _same(a: nn.Module, b: nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def test_lightning_monitor_off_and_on_train_bitwise_alike_and_log(tmp_path):
    plain, _ = _fit(tmp_path / "plain", None, clip=0.05)
    off, _ = _fit(tmp_path / "off", {"every_n_steps": 0}, clip=0.05)
    on, metrics = _fit(tmp_path / "on", {"every_n_steps": 1}, clip=0.05)
    _same(plain, off)
    _same(plain, on)
    assert off.monitor_cb.monitor is None
    history = list(on.monitor_cb.monitor.history)
    assert [r["step"] for r in history] == [0.0, 1.0, 2.0, 3.0]
    groups = on.monitor_cb.monitor.groups
    # the tapped modules and the depth-2 prefixes an MTA gradient reaches; never the heads
    assert {"model", "stack.caption_head.visual_blocks.1", "stack.det_head", "stack.caption_head.llm",
            "stack.caption_head", "stack.backbone"} <= set(groups)
    assert not any(n.startswith("mta.") for members in groups.values() for n in members)
    with open(metrics) as f:
        rows = [r for r in csv.DictReader(f) if r.get("train/mta/monitor/grad_total_preclip")]
    assert len(rows) == 4
    for key in ("model/grad_task", "model/grad_bla", "model/grad_dca", "model/cos_mta_task",
                "stack.caption_head/grad_bla", "grad_stack_preclip"):
        assert f"train/mta/monitor/{key}" in rows[0], key
    # logged before clipping: the clip value is far below the logged norm
    assert all(float(r["train/mta/monitor/grad_total_preclip"]) > 0.05 for r in rows)
    assert all(-1 <= h["model/cos_mta_task"] <= 1 for h in history)
    # the CSV logger's file reads back as the history, and plots
    from mta_plugin.metrics.plotting import plot_monitor
    from mta_plugin.monitor import read_monitor_csv

    back = read_monitor_csv(metrics.parent.parent)  # a folder above metrics.csv works too
    assert [r["step"] for r in back] == [r["step"] for r in history]
    for got, want in zip(back, history):
        assert set(got) == set(want)
        for key, value in want.items():
            assert got[key] == pytest.approx(value, rel=1e-5, nan_ok=True), key
    png = tmp_path / "monitor.png"
    fig = plot_monitor({"a": metrics, "b": history}, png, groups=["model", "stack.caption_head"])
    assert png.stat().st_size > 10_000 and len(fig.axes) == 3 * 4


def test_monitored_steps_reach_the_logger_whatever_log_every_n_steps(tmp_path):
    model = LitStack()
    cb = MTACallback(_cfg(monitor={"every_n_steps": 3}), text_encoder=HashingTextEncoder(12))
    trainer = _trainer(tmp_path, [cb], steps=7)
    trainer.log_every_n_steps = 3  # Lightning writes steps 2 and 5 only; the monitor runs at 0, 3, 6
    trainer.fit(model, _loader())
    with open(Path(trainer.logger.log_dir) / "metrics.csv") as f:
        steps = [int(r["step"]) for r in csv.DictReader(f) if r.get("train/mta/monitor/grad_total_preclip")]
    assert steps == [0, 3, 6] == [int(r["step"]) for r in cb.monitor.history]
