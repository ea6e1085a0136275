"""The small MLP used for every projection Φ of both heads."""

from __future__ import annotations

from torch import nn

from mta_plugin.errors import MTAConfigError


def projection_mlp(in_dim: int, out_dim: int, hidden_dim: int | None, num_layers: int, name: str) -> nn.Module:
    """``Linear`` (``num_layers == 1``) or ``Linear → GELU → ... → Linear`` with ``hidden_dim`` units."""
    for key, value in (("in_dim", in_dim), ("out_dim", out_dim)):
        if not (isinstance(value, int) and value > 0):
            raise MTAConfigError(f"Expected `{name}.{key}` to be a positive int, got {value!r}")
    if num_layers < 1:
        raise MTAConfigError(f"Expected `{name}.num_layers` >= 1, got {num_layers}")
    if num_layers == 1:
        return nn.Linear(in_dim, out_dim)
    hidden = hidden_dim or max(in_dim, out_dim)
    layers: list[nn.Module] = [nn.Linear(in_dim, hidden), nn.GELU()]
    for _ in range(num_layers - 2):
        layers += [nn.Linear(hidden, hidden), nn.GELU()]
    layers.append(nn.Linear(hidden, out_dim))
    return nn.Sequential(*layers)
