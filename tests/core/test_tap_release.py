"""``MTA.compute`` releases the taps' captures: the caption logits do not live through the backward for MTA's sake.

Before the release, the slots held the step's captured tensors until the step ended, and the Lightning callback
ends it in ``on_train_batch_end``, after the backward: the caption logits ``[M, T, V]`` stayed alive through the
backward although no graph needs them (DCA's token mean saves only its weights). At TOD3Cap's real size with
Llama 3's vocabulary that was 1.07 GB, 3.0 % of the step's memory (``benchmarks/bench_mta_flops.py``,
``docs/performance.md``).
"""

from __future__ import annotations

import gc
import weakref

import pytest
import torch
from torch import nn

from mta_plugin import MTA
from mta_plugin.errors import TapError
from mta_plugin.text import HashingTextEncoder

H, V, C, BOX = 8, 11, 3, 5


class Stack(nn.Module):
    """Detection outputs ``det`` and a captioner ``cap`` (box → blocks → ``lm`` logits ``[n, T, V]``)."""

    def __init__(self) -> None:
        super().__init__()
        self.det = nn.Linear(4, C + BOX)
        self.box = nn.Linear(BOX, H)
        self.blocks = nn.ModuleList([nn.Linear(H, H) for _ in range(2)])
        self.lm = nn.Linear(H, V)

    def caption(self, boxes: torch.Tensor, steps: int) -> torch.Tensor:
        x = self.box(boxes)
        for block in self.blocks:
            x = torch.tanh(block(x))
        return self.lm(x[:, None] * torch.arange(1, steps + 1, dtype=x.dtype)[None, :, None])

    def forward_train(self, x: torch.Tensor, loop: bool) -> torch.Tensor:
        boxes = self.det(x)[..., C:]
        if loop:  # one captioner call per sample (`call: all`)
            logits = [self.caption(boxes[b], 4) for b in range(boxes.shape[0])]
            return sum(_task_loss(lg) for lg in logits)
        return _task_loss(self.caption(boxes.flatten(0, 1), 4))


def _task_loss(logits: torch.Tensor) -> torch.Tensor:
    """A language-model loss: cross-entropy keeps its log-softmax for the backward, not the logits."""
    return torch.nn.functional.cross_entropy(logits.flatten(0, 1), torch.zeros(logits.shape[0] * logits.shape[1],
                                             dtype=torch.long))


def _attach(loop: bool) -> tuple[Stack, MTA]:
    torch.manual_seed(0)
    stack = Stack()
    call = {"call": "all"} if loop else {}
    config = {
        "bla": {"tap": {"module": "blocks.{layer_index}", **call}, "layer": 1, "in_dim": H, "init": "default"},
        "dca": {"cls_tap": "det|[..., :3]", "box_tap": "det|[..., 3:]", "caption_tap": {"module": "lm", **call},
                "num_classes": C, "box_dim": BOX, "caption_dim": V, "dim": 4, "num_prompts": 2,
                "caption_projection": "low_rank"},
    }
    return stack, MTA.attach(stack, config, text_encoder=HashingTextEncoder(dim=6))


def _targets() -> dict:
    return {
        "captions": ["a car", "a bus", "a cone", "a van"],
        "query_index": torch.tensor([[0, 0], [0, 1], [1, 0], [1, 1]]),
        "caption_mask": torch.ones(4, 4, dtype=torch.bool),
    }


@pytest.mark.parametrize("loop", [False, True], ids=["one-call", "call-all"])
def test_the_logits_are_freed_before_the_backward_once_compute_has_read_them(loop: bool) -> None:
    stack, mta = _attach(loop)
    x = torch.randn(2, 2, 4, generator=torch.Generator().manual_seed(1))
    logits: list[weakref.ref] = []
    hook = stack.lm.register_forward_hook(lambda m, a, out: logits.append(weakref.ref(out)))
    with mta.step():  # the callback's lifecycle: the backward runs while the step is still armed
        task = stack.forward_train(x, loop)
        out = mta.compute(**_targets())
        gc.collect()
        assert logits and all(ref() is None for ref in logits)  # nothing keeps the [M, T, V] logits any more
        assert all(tap.value is None for tap in mta.taps)
        (task + out.loss).backward()
    hook.remove()
    head_grads = [p.grad for p in mta.parameters() if p.requires_grad]
    assert head_grads and all(g is not None for g in head_grads)
    assert stack.det.weight.grad is not None and stack.det.weight.grad.abs().sum() > 0


def test_a_second_compute_in_one_step_is_refused_naming_the_release() -> None:
    stack, mta = _attach(loop=False)
    with mta.step():
        stack.forward_train(torch.randn(2, 2, 4), loop=False)
        mta.compute(**_targets())
        with pytest.raises(TapError, match="released this step's capture.*once per training step"):
            mta.compute(**_targets())
    with mta.step():  # the next step captures afresh
        stack.forward_train(torch.randn(2, 2, 4), loop=False)
        assert mta.compute(**_targets()).loss.requires_grad
