"""List every module of a model with the type and shape of what it returned in one forward.

This is what a user reads to choose tap paths and selectors (``mta-inspect``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from mta_plugin.selectors import describe_value


@dataclass
class ModuleRecord:
    """One row of the inspection table."""

    path: str
    type_name: str
    num_params: int
    calls: int
    output: str


def inspect_modules(model: nn.Module, run: Callable[[], Any], max_depth: int | None = None) -> list[ModuleRecord]:
    """Run ``run()`` once with a temporary hook on every module and record each module's output.

    All temporary hooks are removed before returning, also when ``run`` raises.

    Example:
        >>> net = nn.Sequential(nn.Linear(2, 3), nn.ReLU())
        >>> rows = inspect_modules(net, lambda: net(torch.zeros(4, 2)))
        >>> [(r.path, r.output) for r in rows]
        [('<root>', 'Tensor(4, 3)'), ('0', 'Tensor(4, 3)'), ('1', 'Tensor(4, 3)')]
    """
    records: dict[str, ModuleRecord] = {}
    handles = []
    for path, module in model.named_modules():
        if max_depth is not None and path and path.count(".") >= max_depth:
            continue
        key = path or "<root>"
        records[key] = ModuleRecord(
            key, type(module).__name__, sum(p.numel() for p in module.parameters(recurse=True)), 0, "(not called)"
        )

        def hook(mod: nn.Module, args: Any, output: Any, key: str = key) -> None:
            rec = records[key]
            rec.calls += 1
            if rec.calls == 1:
                rec.output = describe_value(output)

        handles.append(module.register_forward_hook(hook))
    try:
        with torch.no_grad():
            run()
    finally:
        for handle in handles:
            handle.remove()
    return list(records.values())


def format_records(records: list[ModuleRecord]) -> str:
    """A plain-text table: path, type, parameters, calls, output."""
    width = max((len(r.path) for r in records), default=4)
    tname = max((len(r.type_name) for r in records), default=4)
    lines = [f"{'module path'.ljust(width)}  {'type'.ljust(tname)}  {'params':>10}  calls  output"]
    for r in records:
        lines.append(
            f"{r.path.ljust(width)}  {r.type_name.ljust(tname)}  {r.num_params:>10,}  {r.calls:>5}  {r.output}"
        )
    return "\n".join(lines)
