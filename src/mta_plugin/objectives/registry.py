"""The registry of alignment objectives: name → :class:`~mta_plugin.objectives.base.Objective` subclass.

BLA and DCA register when :mod:`mta_plugin.objectives` is imported; another objective registers with
:func:`register_objective` and is configured by its own section ``mta.<name>``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, TypeVar

from mta_plugin.errors import MTAConfigError

if TYPE_CHECKING:
    from mta_plugin.config import MTAConfig
    from mta_plugin.objectives.base import Objective

_REGISTRY: dict[str, type[Objective]] = {}
_Kind = TypeVar("_Kind", bound="type[Objective]")


def register_objective(kind: _Kind) -> _Kind:
    """Register an :class:`~mta_plugin.objectives.base.Objective` subclass under its ``name`` (a class decorator).

    Its section ``mta.<name>`` is then read with its ``config_class`` (a dataclass with ``enabled`` and
    ``weight``); the objective is on where that section is given and enabled.

    Raises:
        MTAConfigError: the name is taken (by another objective or a top-level ``mta`` key), or the config
            class is no dataclass with ``enabled`` and ``weight``.
    """
    from mta_plugin.config import MTAConfig

    name = getattr(kind, "name", None)
    if not isinstance(name, str) or not name.isidentifier():
        raise MTAConfigError(f"Expected `{kind.__name__}.name` to be an identifier, got {name!r}")
    taken = {f.name for f in dataclasses.fields(MTAConfig)} - {"bla", "dca"}
    if name in taken or (name in _REGISTRY and _REGISTRY[name] is not kind):
        raise MTAConfigError(f"Expected a new objective name, but `{name}` is taken (`mta.{name}` exists)")
    config_class = getattr(kind, "config_class", None)
    fields = {f.name for f in dataclasses.fields(config_class)} if dataclasses.is_dataclass(config_class) else set()
    if not {"enabled", "weight"} <= fields:
        raise MTAConfigError(
            f"Expected `{kind.__name__}.config_class` to be a dataclass with `enabled` and `weight` fields, "
            f"got {config_class!r}"
        )
    _REGISTRY[name] = kind
    return kind


def unregister_objective(name: str) -> None:
    """Forget a registered objective (BLA and DCA stay)."""
    if name in ("bla", "dca"):
        raise MTAConfigError(f"Expected an added objective, got the built-in `{name}`")
    _REGISTRY.pop(name, None)


def registered_objectives() -> dict[str, type[Objective]]:
    """Every registered objective by name, BLA and DCA first, then in registration order."""
    import mta_plugin.objectives  # noqa: F401  (registers BLA and DCA)

    return dict(_REGISTRY)


def _classes(config: MTAConfig) -> dict[str, tuple[type[Objective], Any]]:
    """Every section of ``config`` with its objective class, in section order."""
    known = registered_objectives()
    found = {}
    for name, section in config.sections().items():
        if name not in known:
            raise MTAConfigError(
                f"Expected `mta.{name}` to configure a registered objective, but none is named `{name}`"
            )
        found[name] = (known[name], section)
    return found


def enabled_objectives(config: MTAConfig, mta: Any) -> list[Objective]:
    """One objective per enabled section of ``config``, for the controller ``mta``: BLA, DCA, then the others."""
    return [kind(section, mta) for kind, section in _classes(config).values() if section.enabled]


def dimension_keys(config: MTAConfig, unset_only: bool = False) -> list[str]:
    """The config keys of the head widths (``mta.bla.in_dim``, ...): of every section, or of the enabled ones unset.

    Example:
        >>> from mta_plugin.config import MTAConfig
        >>> dimension_keys(MTAConfig.from_dict({"enabled": False, "dca": {"num_classes": 10}}), unset_only=True)
        ['mta.bla.in_dim', 'mta.dca.box_dim', 'mta.dca.caption_dim']
    """
    keys = []
    for name, (kind, section) in _classes(config).items():
        for key in kind.dimensions.values():
            if not unset_only or (section.enabled and getattr(section, key) is None):
                keys.append(f"mta.{name}.{key}")
    return keys
