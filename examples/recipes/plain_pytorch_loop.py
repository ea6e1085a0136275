"""MTA without Lightning (e.g. inside an mmcv / plain PyTorch training loop).

Run:  python examples/recipes/plain_pytorch_loop.py
"""

from __future__ import annotations

import torch
from torch import nn

from mta_plugin import MTA, export_program
from mta_plugin.text import HashingTextEncoder


class Stack(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(nn.Linear(8, 8) for _ in range(4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = torch.tanh(block(x))
        return x


model = Stack()
mta = MTA.attach(model, {"bla": {"tap": "blocks.{layer_index}", "layer": 2, "in_dim": 8}, "dca": {"enabled": False}},
                 text_encoder=HashingTextEncoder(dim=16))
optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)  # built after attach: trains the heads too
captions = ["a parked car", "a walking pedestrian", "a traffic cone"]
for _ in range(50):
    with mta.step():  # arms the hooks for exactly this step
        out = model(torch.randn(3, 8))
        loss = out.pow(2).mean() + mta.compute(captions=captions).loss
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
print("final loss", float(loss))
program = export_program(model, (torch.randn(3, 8),))  # hooks and heads removed for the export
print("exported parameters:", sorted(program.state_dict))
