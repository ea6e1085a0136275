"""Small numpy helpers shared by the vectorised metrics, and their one way of returning numbers."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch


def scalar_tensors(values: Mapping[str, float], device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
    """Plain numbers as 0-d float64 tensors (torchmetrics' convention), for the class and functional metrics.

    Tensors are what ``MetricCollection`` and ``LightningModule.log_dict`` take as is; float64 keeps the values
    equal to the references to 1e-9. ``float(v)`` gives the plain number back.

    Example:
        >>> scalar_tensors({"mAP": 0.5})
        {'mAP': tensor(0.5000, dtype=torch.float64)}
    """
    return {k: torch.tensor(float(v), dtype=torch.float64, device=device) for k, v in values.items()}


def sorted_unique(values: np.ndarray) -> np.ndarray:
    """``np.unique`` by one sort (numpy 2's ``np.unique`` is several times slower on int64 keys).

    Example:
        >>> sorted_unique(np.array([3, 1, 3, 2])).tolist()
        [1, 2, 3]
    """
    ordered = np.sort(values)
    return ordered[np.r_[True, ordered[1:] != ordered[:-1]]] if len(ordered) else ordered


def run_starts(sorted_values: np.ndarray) -> np.ndarray:
    """Indices where a new value starts in an already sorted array."""
    if len(sorted_values) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.r_[True, sorted_values[1:] != sorted_values[:-1]])


def expand_ranges(starts: np.ndarray, stops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All ``(k, i)`` with ``starts[k] <= i < stops[k]``, ``k`` ascending.

    Example:
        >>> [a.tolist() for a in expand_ranges(np.array([5, 0]), np.array([7, 1]))]
        [[0, 0, 1], [5, 6, 0]]
    """
    sizes = stops - starts
    owner = np.repeat(np.arange(len(starts), dtype=np.int64), sizes)
    first = np.cumsum(sizes) - sizes
    return owner, np.arange(int(sizes.sum()), dtype=np.int64) - np.repeat(first - starts, sizes)
