"""Building a head from its config section: the section's fields that the head's constructor takes, by name."""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any


def config_kwargs(head: type, config: Any, **given: Any) -> dict[str, Any]:
    """Keyword arguments of ``head(...)``: the fields of the dataclass ``config`` that it takes, then ``given``.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Section:
        ...     enabled: bool = True
        ...     width: int | None = None
        ...     depth: int = 2
        >>> class Head:
        ...     def __init__(self, width: int, depth: int = 1) -> None: ...
        >>> config_kwargs(Head, Section(), width=8)
        {'width': 8, 'depth': 2}
    """
    accepted = inspect.signature(head).parameters
    taken = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name in accepted}
    return {**taken, **given}
