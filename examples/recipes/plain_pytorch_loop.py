"""MTA without Lightning (e.g. inside an mmcv / plain PyTorch training loop).

Run:  python examples/recipes/plain_pytorch_loop.py

The order matters: attach first, then build the optimizer, so that it holds the heads
(``model.mta``). An optimizer built before attach would leave BLA/DCA untrained; MTA warns
about it (``MTAWarning``) by the second step and names the fix.
"""

from __future__ import annotations

import torch
from torch import nn

from mta_plugin import MTA, export_program
from mta_plugin.core import optimizer_param_groups
from mta_plugin.text import HashingTextEncoder


class Stack(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(nn.Linear(8, 8) for _ in range(4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = torch.tanh(block(x))
        return x


def main() -> None:
    torch.manual_seed(0)
    model = Stack()
    config = {"bla": {"tap": "blocks.{layer_index}", "layer": 2, "in_dim": 8}, "dca": {"enabled": False}}
    mta = MTA.attach(model, config, text_encoder=HashingTextEncoder(dim=16))  # 1. attach
    # 2. then the optimizer: the model's parameters and the heads' (own group, `mta.lr` if set). Only `lr` is
    #    given, so every other hyper-parameter is AdamW's own default. `model.parameters()` works as well.
    optimizer = torch.optim.AdamW(optimizer_param_groups(model, lr=1e-2), lr=1e-2)
    captions = ["a parked car", "a walking pedestrian", "a traffic cone"]
    for _ in range(50):
        with mta.step():  # arms the hooks for exactly this step
            out = model(torch.randn(3, 8))
            loss = out.pow(2).mean() + mta.compute(captions=captions).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    print("final loss", loss.item(), "| heads trained:", sum(p.numel() for p in mta.parameters()), "parameters")
    program = export_program(model, (torch.randn(3, 8),))  # hooks and heads removed for the export
    print("exported parameters:", sorted(program.state_dict))


if __name__ == "__main__":
    main()
