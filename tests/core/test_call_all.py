"""``call: all``: a captioner called once per sample, as TOD3Cap's LLaMA adapter is."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from mta_plugin import MTA
from mta_plugin.errors import TapError
from mta_plugin.taps import TapSet, TapSpec
from mta_plugin.text import HashingTextEncoder

H, V, C, BOX = 8, 11, 3, 5


class Captioner(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.box = nn.Linear(BOX, H)
        self.blocks = nn.ModuleList([nn.Linear(H, H) for _ in range(2)])
        self.lm = nn.Linear(H, V)

    def forward(self, boxes: torch.Tensor, steps: int) -> torch.Tensor:
        x = self.box(boxes)
        for block in self.blocks:
            x = torch.tanh(block(x))
        positions = torch.arange(steps, dtype=x.dtype)[None, :, None]
        return self.lm(x[:, None] * (1 + positions))  # logits [n, steps, V]


class Stack(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.det = nn.Linear(4, C + BOX)
        self.cap = Captioner()

    def forward_train(self, x: torch.Tensor, per_sample: list[list[int]], steps: list[int], loop: bool) -> None:
        out = self.det(x)  # [B, Q, C + BOX]
        self.cls, self.boxes = out[..., :C], out[..., C:]
        if loop:  # TOD3Cap: the adapter once per sample, that sample's objects and caption length
            for b, queries in enumerate(per_sample):
                self.cap(self.boxes[b, queries], steps[b])
        else:
            rows = torch.cat([self.boxes[b, q] for b, q in enumerate(per_sample)])
            self.cap(rows, max(steps))


def _config(call: str | None) -> dict:
    extra = {"call": call} if call else {}
    return {
        "bla": {"tap": {"module": "cap.blocks.{layer_index}", **extra}, "layer": 1, "in_dim": H, "init": "default"},
        "dca": {"cls_tap": "det|[..., :3]", "box_tap": "det|[..., 3:]", "caption_tap": {"module": "cap", **extra},
                "num_classes": C, "box_dim": BOX, "caption_dim": V, "dim": 4, "num_prompts": 2},
    }


def _loss(loop: bool, steps: list[int]) -> torch.Tensor:
    torch.manual_seed(0)
    stack = Stack()
    mta = MTA.attach(stack, _config("all" if loop else None), text_encoder=HashingTextEncoder(dim=6))
    per_sample = [[0, 2, 3], [1, 4]]
    x = torch.randn(2, 5, 4, generator=torch.Generator().manual_seed(1))
    query_index = torch.tensor([[b, q] for b, qs in enumerate(per_sample) for q in qs])
    mask = torch.zeros(5, max(steps), dtype=torch.bool)
    row = 0
    for b, qs in enumerate(per_sample):
        mask[row : row + len(qs), : steps[b]] = True
        row += len(qs)
    captions = ["a car", "a bus", "a cone", "a van", "a man"]
    with mta.step():
        stack.forward_train(x, per_sample, steps, loop)
        out = mta.compute(captions=captions, query_index=query_index, caption_mask=mask)
    assert out.num_objects == 5
    return out.loss


@pytest.mark.parametrize("steps", [[4, 4], [3, 6]], ids=["same-length", "different-lengths"])
def test_per_sample_calls_with_call_all_equal_the_batched_single_call(steps):
    torch.testing.assert_close(_loss(loop=True, steps=steps), _loss(loop=False, steps=steps))


def test_call_all_pads_and_concatenates_in_call_order():
    net = nn.Identity()
    taps = TapSet(net, {"x": TapSpec("", "", "all")})
    taps.attach()
    with taps.step():
        net(torch.ones(1, 2))
        net(torch.full((2, 3), 2.0))
        got = taps["x"].get()
    assert got.tolist() == [[1, 1, 0], [2, 2, 2], [2, 2, 2]]
    with taps.step():
        net(torch.ones(2))
        net(torch.ones(1, 2))
        with pytest.raises(TapError, match="same number of dims"):
            taps["x"].get()
