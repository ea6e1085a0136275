"""The registry of alignment objectives: name → :class:`~mta_plugin.objectives.base.Objective` subclass.

BLA and DCA register when :mod:`mta_plugin.objectives` is imported (importing this module does it); another
objective registers with :func:`register_objective` and is configured by its own section ``mta.<name>``,
whose dataclass goes into the config's section registry (:func:`mta_plugin.config.register_section`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, TypeVar

from mta_plugin.config import register_section, unregister_section
from mta_plugin.errors import MTAConfigError

if TYPE_CHECKING:
    from mta_plugin.config import MTAConfig
    from mta_plugin.objectives.base import Objective

_REGISTRY: dict[str, type[Objective]] = {}
_BUILT_IN = ("bla", "dca")
SHARED_STEP_INPUTS = ("captions", "text_embeddings", "query_index", "caption_mask", "valid", "batch_size")
"""The named arguments of ``MTA.compute`` (and ``MTAMixin.mta_loss``): no objective declares them as its own."""
_Kind = TypeVar("_Kind", bound="type[Objective]")


def register_objective(kind: _Kind) -> _Kind:
    """Register an :class:`~mta_plugin.objectives.base.Objective` subclass under its ``name`` (a class decorator).

    Its section ``mta.<name>`` is then read with its ``config_class`` (a dataclass with ``enabled`` and
    ``weight``); the objective is on where that section is given and enabled. Its counters must be named
    ``<name>_<what>`` (they share one dict in checkpoints with every other objective's).

    Raises:
        MTAConfigError: the name is taken (by another objective or a top-level ``mta`` key), the config
            class is no dataclass with ``enabled`` and ``weight``, or a counter is not named after the objective.
    """
    name = getattr(kind, "name", None)
    if not isinstance(name, str) or not name.isidentifier():
        raise MTAConfigError(f"Expected `{kind.__name__}.name` to be an identifier, got {name!r}")
    if name in _REGISTRY and _REGISTRY[name] is not kind:
        raise MTAConfigError(f"Expected a new objective name, but `{name}` is taken (`mta.{name}` exists)")
    foreign = [c for c in kind.counter_names if not c.startswith(f"{name}_")]
    if foreign:
        raise MTAConfigError(f"Expected the counters of `{kind.__name__}` to be named `{name}_<what>`, got {foreign}")
    shared = sorted(set(kind.step_inputs) & set(SHARED_STEP_INPUTS))
    if shared:
        raise MTAConfigError(
            f"Expected the step inputs of `{kind.__name__}` to be its own, but {shared} are arguments every objective "
            "shares (MTA.compute's named arguments)"
        )
    register_section(name, getattr(kind, "config_class", None), on_by_default=name in _BUILT_IN)  # type: ignore[arg-type]
    _REGISTRY[name] = kind
    return kind


def unregister_objective(name: str) -> None:
    """Forget a registered objective and its section (BLA and DCA stay)."""
    if name in _BUILT_IN:
        raise MTAConfigError(f"Expected an added objective, got the built-in `{name}`")
    _REGISTRY.pop(name, None)
    unregister_section(name)


def registered_objectives() -> dict[str, type[Objective]]:
    """Every registered objective by name, BLA and DCA first, then in registration order."""
    return dict(_REGISTRY)


def _classes(config: MTAConfig) -> dict[str, tuple[type[Objective], Any]]:
    """Every section of ``config`` with its objective class, in section order."""
    found = {}
    for name, section in config.sections.items():
        if name not in _REGISTRY:
            raise MTAConfigError(
                f"Expected `mta.{name}` to configure a registered objective, but none is named `{name}`"
            )
        found[name] = (_REGISTRY[name], section)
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


def require_dimensions(config: MTAConfig, where: str) -> None:
    """Raise unless every enabled head width is set in ``config``: a model built by a registry (mmengine, mmcv
    1.x) is built before any data exists, so no probe forward can infer the widths. ``where`` names the config
    the user should set them in."""
    needed = dimension_keys(config, unset_only=True)
    if needed:
        raise MTAConfigError(
            f"Expected {', '.join(f'`{k}`' for k in needed)} to be set in {where}: the registry builds the model "
            "before any data exists, so no probe forward can infer them. HINT: e.g. `bla.in_dim` = the Q-Former "
            "width (TOD3Cap: 768), `dca.caption_dim` = the LM vocabulary (32000)."
        )
