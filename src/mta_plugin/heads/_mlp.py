"""The small MLP used for every projection Φ of both heads."""

from __future__ import annotations

from torch import nn

from mta_plugin.errors import MTAConfigError


def projection_mlp(
    in_dim: int,
    out_dim: int,
    hidden_dim: int | None,
    num_layers: int,
    name: str,
    rank: int | None = None,
) -> nn.Module:
    """``Linear`` (``num_layers == 1``) or ``Linear → GELU → ... → Linear`` with ``hidden_dim`` units.

    ``hidden_dim=None`` means ``max(in_dim, out_dim)``: right for narrow inputs (class scores, box codes,
    a Q-Former token), wrong for a vocabulary-wide one, whose caller must pass a width (see ``DCAHead``).
    ``rank`` factorises the first layer through ``rank`` units (``Linear(in, rank, bias=False)`` first), so
    its cost is ``in_dim · rank`` instead of ``in_dim · hidden``; it is ignored when ``rank >= in_dim``.

    Example:
        >>> mlp = projection_mlp(128_256, 256, 256, 2, "dca.cap_proj", rank=64)
        >>> sum(p.numel() for p in mlp.parameters())
        8290816
    """
    for key, value in (("in_dim", in_dim), ("out_dim", out_dim)):
        if not (isinstance(value, int) and value > 0):
            raise MTAConfigError(f"Expected `{name}.{key}` to be a positive int, got {value!r}")
    if num_layers < 1:
        raise MTAConfigError(f"Expected `{name}.num_layers` >= 1, got {num_layers}")
    if rank is not None and not (isinstance(rank, int) and rank > 0):
        raise MTAConfigError(f"Expected `{name}.rank` to be a positive int or null, got {rank!r}")
    if rank is not None and rank < in_dim:  # a rank >= in_dim would save nothing: plain first layer then
        first = nn.Linear(in_dim, rank, bias=False)
        return nn.Sequential(first, projection_mlp(rank, out_dim, hidden_dim, num_layers, name))
    if hidden_dim is not None and not (isinstance(hidden_dim, int) and hidden_dim > 0):
        raise MTAConfigError(f"Expected `{name}.hidden_dim` to be a positive int or null, got {hidden_dim!r}")
    if num_layers == 1:
        return nn.Linear(in_dim, out_dim)
    hidden = hidden_dim or max(in_dim, out_dim)
    layers: list[nn.Module] = [nn.Linear(in_dim, hidden), nn.GELU()]
    for _ in range(num_layers - 2):
        layers += [nn.Linear(hidden, hidden), nn.GELU()]
    layers.append(nn.Linear(hidden, out_dim))
    return nn.Sequential(*layers)
