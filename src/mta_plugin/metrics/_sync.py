"""A torchmetrics sync that survives a rank without data.

torchmetrics replaces an empty list state by ``torch.tensor([])`` in the metric's float
dtype before gathering; for uint8 / int64 / [K, 9] states that rank would then send a
tensor of another dtype or rank than the others and the gather fails or hangs. Empty
states are given their real dtype and trailing shape first.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import torch
from torchmetrics import Metric
from torchmetrics.utilities.distributed import gather_all_tensors

from mta_plugin.metrics.functional._arrays import scalar_tensors


class TypedListStateMetric(Metric):
    """A ``Metric`` whose list states declare their dtype and trailing shape in ``STATE_SPECS``."""

    STATE_SPECS: ClassVar[dict[str, tuple[torch.dtype, tuple[int, ...]]]] = {}

    def _add_list_states(self) -> None:
        for name in self.STATE_SPECS:
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def _sync_dist(self, dist_sync_fn: Callable = gather_all_tensors, process_group: Any | None = None) -> None:
        for name, (dtype, tail) in self.STATE_SPECS.items():
            value = getattr(self, name)
            if isinstance(value, list) and not value:
                setattr(self, name, [torch.zeros((0, *tail), dtype=dtype, device=self.device)])
        super()._sync_dist(dist_sync_fn, process_group)

    def _as_tensors(self, values: Mapping[str, float]) -> dict[str, torch.Tensor]:
        """Plain numbers as 0-d float64 tensors on the metric's device (see :func:`scalar_tensors`)."""
        return scalar_tensors(values, self.device)

    def _state_tensor(self, name: str) -> torch.Tensor:
        """A list state (before sync) or a concatenated one (after sync) as one CPU tensor."""
        dtype, tail = self.STATE_SPECS[name]
        value = getattr(self, name)
        if isinstance(value, torch.Tensor):
            return value.to("cpu", dtype).reshape(-1, *tail)
        if not value:
            return torch.zeros((0, *tail), dtype=dtype)
        return torch.cat([v.to("cpu", dtype).reshape(-1, *tail) for v in value])
