"""Taps: path resolution, selectors, one slot per step, removal, checkpoint recompute."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from mta_plugin.errors import TapError
from mta_plugin.selectors import Selector
from mta_plugin.taps import TapSet, TapSpec


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 4), nn.ModuleList([nn.Linear(4, 4), nn.Linear(4, 4)]))


class Net(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.enc = nn.Linear(3, 4)
        self.blocks = nn.ModuleList([nn.Linear(4, 4), nn.Linear(4, 4)])

    def forward(self, x, ckpt: str | None = None):
        h = self.enc(x)
        for block in self.blocks:
            if ckpt is None:
                h = block(h)
            else:
                h = checkpoint(block, h, use_reentrant=(ckpt == "reentrant"))
        return {"out": h, "pair": (h, h.sum())}


def test_wrong_path_lists_close_names_and_registers_nothing():
    net = Net()
    with pytest.raises(TapError, match="`blocks.1`") as err:
        TapSet(net, {"ok": TapSpec("enc"), "bad": TapSpec("blocks.7")})
    assert "mta-inspect" in str(err.value)
    assert all(not m._forward_hooks for m in net.modules())


def test_selector_forms():
    out = {"out": torch.arange(6).view(2, 3), "pair": (torch.ones(2), 5)}
    assert Selector("['out'][:, 0]")(out).tolist() == [0, 3]
    assert Selector("['pair'][1]")(out) == 5
    assert Selector("['out'][-1, 1:]")(out).tolist() == [4, 5]
    with pytest.raises(TapError, match="does not fit the output of `m`"):
        Selector("['missing']")(out, where="m")
    with pytest.raises(TapError, match="Expected selector"):
        Selector("[__import__('os')]")
    with pytest.raises(TapError, match="start with"):
        Selector("out")


def test_captures_once_per_step_only_when_armed_with_grad():
    net = Net()
    taps = TapSet(net, {"b0": TapSpec("blocks.0", call="first")})
    taps.attach()
    net(torch.randn(2, 3))
    assert taps["b0"].fired == 0  # not armed: outside a training step
    with taps.step():
        x1 = torch.randn(2, 3)
        first = net.blocks[0](net.enc(x1))
        net(torch.randn(2, 3))  # a second call in the same step must not overwrite (`call: first`)
        assert taps["b0"].fired == 2
        torch.testing.assert_close(taps["b0"].get(), first)
        with torch.no_grad():
            net(torch.randn(2, 3))
        assert taps["b0"].fired_without_grad == 1
    assert taps["b0"].value is None  # nothing survives the step
    with pytest.raises(TapError, match="outside a training step"):
        taps["b0"].get()


def test_tap_that_did_not_fire_and_no_grad_errors():
    net = Net()
    taps = TapSet(net, {"b1": TapSpec("blocks.1")})
    taps.attach()
    with taps.step():
        net.enc(torch.randn(1, 3))
        with pytest.raises(TapError, match="did not fire"):
            taps["b1"].get()
    with taps.step():
        with torch.no_grad():
            net(torch.randn(1, 3))
        with pytest.raises(TapError, match="use_reentrant"):
            taps["b1"].get()


def test_attach_twice_is_noop_and_detach_removes_only_own_hooks():
    net = Net()
    user_calls = []
    user = net.blocks[0].register_forward_hook(lambda m, a, o: user_calls.append(1))
    taps = TapSet(net, {"b0": TapSpec("blocks.0"), "b0sel": TapSpec("blocks.0", "[0]")})
    taps.attach()
    taps.attach()
    assert len(net.blocks[0]._forward_hooks) == 3
    taps.detach()
    assert len(net.blocks[0]._forward_hooks) == 1
    net(torch.randn(1, 3))
    assert user_calls == [1]
    user.remove()


def test_exception_mid_forward_leaves_no_captured_tensor():
    net = Net()
    taps = TapSet(net, {"b0": TapSpec("blocks.0")})
    taps.attach()
    with pytest.raises(RuntimeError):
        with taps.step():
            net.blocks[0](torch.randn(1, 4))
            raise RuntimeError("boom")
    assert not taps.armed and taps["b0"].value is None and taps["b0"].fired == 0
    taps.detach()
    assert taps.num_hooks() == 0 and not net.blocks[0]._forward_hooks


def test_non_reentrant_checkpoint_recompute_does_not_overwrite_capture():
    net = Net()
    taps = TapSet(net, {"b1": TapSpec("blocks.1")})
    taps.attach()
    # Without early stop the recomputation runs the whole block, so the hook fires again.
    with taps.step(), torch.utils.checkpoint.set_checkpoint_early_stop(False):
        out = net(torch.randn(2, 3, requires_grad=True), ckpt="non_reentrant")
        captured = taps["b1"].get()
        assert captured.requires_grad
        (captured.sum() + out["out"].sum()).backward()  # backward recomputes block forwards
        assert taps["b1"].fired == 2  # forward + recompute, first one kept
        assert (taps["b1"].calls, taps["b1"].recomputed) == (1, 1)  # the recompute is not a second call
        assert taps["b1"].get() is captured
    assert net.blocks[1].weight.grad is not None


def test_reentrant_checkpoint_is_reported():
    net = Net()
    taps = TapSet(net, {"b1": TapSpec("blocks.1")})
    taps.attach()
    with taps.step():
        net(torch.randn(2, 3, requires_grad=True), ckpt="reentrant")
        with pytest.raises(TapError, match="use_reentrant=True"):
            taps["b1"].get()
