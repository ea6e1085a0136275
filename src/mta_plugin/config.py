"""Typed MTA configuration, built from a plain dict or an OmegaConf node: the schema of the ``mta:`` block.

These dataclasses are the one schema of ``mta:``: their defaults are the defaults (the Hydra group
``conf/mta/`` starts from a node generated from them, :func:`default_mta_node`), their checks the checks.
:class:`MTAConfig` holds the settings every objective shares and one *section* per objective (``mta.bla``,
``mta.dca``, ``mta.<name>`` of a registered one), read with the section's own dataclass from the section
registry (:func:`register_section`; :func:`mta_plugin.objectives.register_objective` registers there) and
validated by that dataclass. Unknown keys are errors (a typo never vanishes silently).

This module imports no torch: ``mta-* --help`` composes the configs without it.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from mta_plugin._typecheck import check_value
from mta_plugin.errors import MTAConfigError, MTAError

if TYPE_CHECKING:
    from mta_plugin.taps import TapSpec

# TOD3Cap's caption for an object without one (its loader's fallback; the released JSON has such records)
TOD3CAP_FALLBACK_CAPTIONS = ("The object is ignored",)


@dataclass
class BLAConfig:
    """BLA settings (``mta.bla``). ``tap.module`` may contain ``{layer}`` (1-based ℓ) or ``{layer_index}`` (ℓ − 1).

    Attributes:
        enabled: BLA on (with ``mta.enabled``).
        weight: λ1.
        tap: the Q-Former block output and the object token, e.g.
            ``{module: caption_head.visual_blocks.{layer_index}, select: "[:, 0]"}`` (``mta-inspect`` lists paths).
        layer: ℓ, the 1-based Q-Former block (the paper: 4 of 8).
        objective: the loss function of Φ^Q(q) against T(o): ``mse`` (the paper's) | ``cosine`` | ``clip``.
        in_dim: the width of q_ℓ; null: read from a probe forward.
        hidden_dim, num_layers: Φ^Q's hidden width (null: max(in, out)) and depth.
        temperature_init: the learnable temperature of ``clip``.
        input_norm: ``layernorm`` (q_ℓ through a parameter-free layer norm before Φ^Q) | ``none``.
        init: ``auto`` (Φ^Q's last layer zero for ``mse``: the first L_BLA is ``mean ||T||²``) | ``zero_last`` |
            ``default``. Both choices are not the paper's; docs/design.md says why.
        control: a negative control of the mechanism (:mod:`mta_plugin.objectives.bla`): ``none`` |
            ``permuted_targets`` | ``stop_gradient``.
    """

    enabled: bool = True
    weight: float = 1.0
    tap: Any = None
    layer: int = 4
    objective: str = "mse"
    in_dim: int | None = None
    hidden_dim: int | None = None
    num_layers: int = 2
    temperature_init: float = 0.07
    input_norm: str = "layernorm"
    init: str = "auto"
    control: str = "none"

    def validate(self) -> None:
        """Raise :class:`MTAConfigError` for an unknown loss, ``input_norm``, ``init`` or ``control``."""
        from mta_plugin.heads.bla import check_bla_options
        from mta_plugin.losses import check_objective

        check_objective(self.objective, "mta.bla.objective")
        check_bla_options(self.input_norm, self.init, self.objective, "mta.bla", self.control)

    def tap_specs(self) -> dict[str, TapSpec]:
        """The one tap of BLA, ``bla``, with ℓ filled into the module path."""
        return {"bla": self.tap_spec()}

    def tap_spec(self) -> TapSpec:
        from mta_plugin.taps import TapSpec

        if self.tap is None:
            raise MTAConfigError(
                "Expected `mta.bla.tap` to name the Q-Former block output, e.g. "
                "{module: 'caption_head.visual_blocks.{layer_index}', select: '[:, 0]'}, got None"
            )
        spec = TapSpec.coerce(self.tap, "mta.bla.tap")
        if not isinstance(self.layer, int) or self.layer < 1:
            raise MTAConfigError(f"Expected `mta.bla.layer` to be an int >= 1 (1-based ℓ), got {self.layer!r}")
        try:
            module = spec.module.format(layer=self.layer, layer_index=self.layer - 1)
        except (KeyError, IndexError) as err:
            raise MTAConfigError(
                f"Expected `mta.bla.tap.module` placeholders to be {{layer}} or {{layer_index}}, got {err}"
            ) from None
        return TapSpec(module, spec.select, spec.call)


@dataclass
class DCAConfig:
    """DCA settings (``mta.dca``): three taps (class scores, box codes, caption logits) and the head's shape.

    Attributes:
        enabled, weight: DCA on (with ``mta.enabled``); λ2.
        cls_tap, box_tap, caption_tap: the detection class scores ``[B, Q, C]``, box codes ``[B, Q, 10]`` and caption
            logits ``[M, T, V]``, each a module path and a selector.
        num_prompts, dim: N shared prompts and the width D (neither given by the paper).
        hidden_dim, num_layers: Φ^cls / Φ^box hidden width (null: max(in, out)) and depth.
        objective: the loss function: ``clip`` (the paper's symmetric InfoNCE) | ``mse`` | ``cosine``.
        temperature_init, max_logit_scale: the CLIP temperature's start and the clamp of its logit scale.
        gather_distributed: the other ranks' rows as extra negatives.
        cls_activation: ``none`` | ``sigmoid`` | ``softmax`` on the class scores before Φ^cls.
        num_classes, box_dim, caption_dim: the widths; null: read from a probe forward.
        caption_projection: Φ^cap's route from the vocabulary: ``auto`` (through the LM's frozen output embedding
            W_out ``[V, H]`` when found, else ``low_rank`` with a warning) | ``output_embedding`` | ``low_rank``.
        output_embedding: the dotted parameter path of W_out relative to the model (e.g. ``llm.lm_head.weight``).
        caption_rank, caption_hidden_dim: ``low_rank`` only: the factorised first layer V → r, hidden width.
        caption_norm: ``layernorm`` (the token-mean logits normalised over V first) | ``none``.
        check_caption_mask: warn once when ``caption_mask`` covers the last logits position of every row.
    """

    enabled: bool = True
    weight: float = 1e-2
    cls_tap: Any = None
    box_tap: Any = None
    caption_tap: Any = None
    num_prompts: int = 16
    dim: int = 256
    hidden_dim: int | None = None
    num_layers: int = 2
    objective: str = "clip"
    temperature_init: float = 0.07
    max_logit_scale: float = 100.0
    gather_distributed: bool = False
    cls_activation: str = "none"
    num_classes: int | None = None
    box_dim: int | None = None
    caption_dim: int | None = None
    caption_projection: str = "auto"
    output_embedding: str | None = None
    caption_rank: int | None = 64
    caption_hidden_dim: int | None = None
    caption_norm: str = "layernorm"
    check_caption_mask: bool = True

    def validate(self) -> None:
        """Raise :class:`MTAConfigError` for an unknown loss or a bad ``caption_projection`` / ``output_embedding``."""
        from mta_plugin.losses import check_objective

        check_objective(self.objective, "mta.dca.objective")
        self.check_caption_projection()

    def check_caption_projection(self) -> None:
        """Raise :class:`MTAConfigError` for a bad ``caption_projection`` / ``output_embedding`` pair."""
        from mta_plugin.heads.dca import CAPTION_PROJECTIONS

        choices = ("auto", *CAPTION_PROJECTIONS)
        if self.caption_projection not in choices:
            raise MTAConfigError(
                f"Expected `mta.dca.caption_projection` to be one of {choices}, got {self.caption_projection!r}"
            )
        if self.output_embedding is not None:
            if not isinstance(self.output_embedding, str) or not self.output_embedding.strip("."):
                raise MTAConfigError(
                    "Expected `mta.dca.output_embedding` to be null or a dotted parameter path relative to the "
                    f"model (e.g. 'caption_head.llm.lm_head.weight'), got {self.output_embedding!r}"
                )
            if self.caption_projection == "low_rank":
                raise MTAConfigError(
                    f"Expected `mta.dca.output_embedding` to be null with `mta.dca.caption_projection: low_rank` "
                    f"(it would be unused), got {self.output_embedding!r}"
                )

    def tap_specs(self) -> dict[str, TapSpec]:
        """The three taps of DCA: ``dca_cls``, ``dca_box``, ``dca_caption``."""
        from mta_plugin.taps import TapSpec

        specs = {}
        for key in ("cls_tap", "box_tap", "caption_tap"):
            value = getattr(self, key)
            if value is None:
                raise MTAConfigError(f"Expected `mta.dca.{key}` to name a module output, got None")
            specs["dca_" + key.removesuffix("_tap")] = TapSpec.coerce(value, f"mta.dca.{key}")
        return specs


@dataclass
class MonitorConfig:
    """Gradient monitor settings (``mta.monitor``): per-group norms of the task / BLA / DCA gradients.

    ``every_n_steps: 0`` switches it off (default). ``groups: null`` monitors the tapped modules and the
    parameter-name prefixes of ``depth`` components that an MTA term's gradient reaches; a list of module
    paths (``stack.caption_head.visual_blocks.0``) monitors those instead. ``max_history`` bounds the
    in-memory history (one dict per monitored step).
    """

    every_n_steps: int = 0
    groups: list[str] | None = None
    depth: int = 2
    max_history: int = 10_000

    def validate(self) -> None:
        """Bounds and list items (the types are checked from the annotations when the config is read)."""
        for name, value, low in (("every_n_steps", self.every_n_steps, 0), ("depth", self.depth, 1),
                                 ("max_history", self.max_history, 1)):
            if value < low:
                raise MTAConfigError(f"Expected `mta.monitor.{name}` to be an int >= {low}, got {value!r}")
        if self.groups is not None and not all(isinstance(g, str) for g in self.groups):
            raise MTAConfigError(
                f"Expected `mta.monitor.groups` to be null or a list of module paths, got {self.groups!r}"
            )


_SECTIONS: dict[str, type] = {}  # section name -> its dataclass, in registration order (BLA, DCA first)
_ON_BY_DEFAULT: set[str] = set()  # sections present with their defaults when a config leaves them out


def register_section(name: str, config_class: type, on_by_default: bool = False) -> None:
    """Read ``mta.<name>`` with ``config_class`` (a dataclass with ``enabled`` and ``weight``).

    ``on_by_default`` sections (BLA's and DCA's) are present with their defaults when a config leaves them out;
    any other is on only where its section is given (and enabled). An optional ``validate()`` method of the
    dataclass checks its values, an optional ``tap_specs()`` its taps (only while it is on).

    Raises:
        MTAConfigError: the name is a top-level ``mta`` key or another class's section, or the class is no
            dataclass with ``enabled`` and ``weight``.
    """
    taken = {f.name for f in dataclasses.fields(MTAConfig)}
    if name in taken or _SECTIONS.get(name, config_class) is not config_class:
        raise MTAConfigError(f"Expected a new objective name, but `{name}` is taken (`mta.{name}` exists)")
    fields = {f.name for f in dataclasses.fields(config_class)} if dataclasses.is_dataclass(config_class) else set()
    if not {"enabled", "weight"} <= fields:
        raise MTAConfigError(
            f"Expected the section class of `mta.{name}` to be a dataclass with `enabled` and `weight` fields, "
            f"got {config_class!r}"
        )
    _SECTIONS[name] = config_class
    if on_by_default:
        _ON_BY_DEFAULT.add(name)


def unregister_section(name: str) -> None:
    """Forget the section ``mta.<name>`` (those on by default stay)."""
    if name not in _ON_BY_DEFAULT:
        _SECTIONS.pop(name, None)


def registered_sections() -> dict[str, type]:
    """Every section's dataclass by name, in registration order (``bla``, ``dca``, then the added ones)."""
    return dict(_SECTIONS)


def _default_sections() -> dict[str, Any]:
    return {name: kind() for name, kind in _SECTIONS.items() if name in _ON_BY_DEFAULT}


@dataclass
class MTAConfig:
    """Top-level MTA settings (the ``mta:`` block of a run config): what every objective shares, and a section each.

    Attributes:
        enabled: MTA on; false: no hooks, no heads, the exact baseline.
        text_encoder: the frozen encoder of the text targets (BLA's): a ``{kind: minilm | hf_clip | precomputed |
            hashing, ...}`` node, a ``_target_`` node, or null (MiniLM); see :mod:`mta_plugin.text`.
        text_cache_dir: a folder caching each caption's embedding across steps and runs (null: memory only).
        on_nonfinite: ``raise`` | ``skip`` (a non-finite alignment loss is skipped, counted and logged).
        lr, weight_decay: the heads' own optimizer settings in ``optimizer_param_groups`` (null: the model's).
        log_prefix: where the framework integrations log (``train/mta/bla``, ...).
        exclude_captions: captions that describe nothing (TOD3Cap's fallback): rows whose GT caption is one of
            them are left out of every objective, counted and logged; compared after strip, casefold and a final
            period; ``[]`` aligns every object.
        attribute: the model attribute holding the heads (``model.mta``: checkpoint keys ``mta.*``).
        seed: the seed of the heads' own CPU stream (never the global one: the data order and the stack's
            initialisation stay the user's).
        monitor: the gradient monitor (:class:`MonitorConfig`).
        sections: every objective's section by name, in registry order (``mta.bla``, ``mta.dca``, then any
            registered one); ``cfg.bla`` is ``cfg.sections["bla"]``.

    Example:
        >>> cfg = MTAConfig.from_dict({"bla": {"tap": "qformer.3|[:, 0]"}, "dca": {"enabled": False}})
        >>> cfg.bla.tap_spec(), cfg.dca.enabled
        (TapSpec(module='qformer.3', select='[:, 0]', call=None), False)
    """

    enabled: bool = True
    text_encoder: Any = None
    text_cache_dir: str | None = None
    on_nonfinite: str = "raise"
    lr: float | None = None
    weight_decay: float | None = None
    log_prefix: str = "train/mta"
    exclude_captions: list[str] = field(default_factory=lambda: list(TOD3CAP_FALLBACK_CAPTIONS))
    attribute: str = "mta"
    seed: int = 0
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    sections: dict[str, Any] = field(default_factory=_default_sections, metadata={"section": True})

    def __getattr__(self, name: str) -> Any:
        """A section by its name: ``cfg.bla`` is ``cfg.sections["bla"]``."""
        sections = self.__dict__.get("sections")
        if sections is not None and name in sections:
            return sections[name]
        raise AttributeError(f"`MTAConfig` has no setting or section `{name}`")

    @property
    def objectives(self) -> dict[str, Any]:
        """The sections of added objectives (those not on by default), as given."""
        return {name: section for name, section in self.sections.items() if name not in _ON_BY_DEFAULT}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | MTAConfig | None) -> MTAConfig:
        """The config of ``data`` (a mapping or an OmegaConf node), every key left out at its default, checked.

        A group file of ``conf/mta/`` read as it is (not composed by Hydra) works too: its ``defaults`` list,
        Hydra's instruction to start from ``mta/schema``, is left out, and the dataclass defaults are what it names.
        """
        if isinstance(data, MTAConfig):
            return data
        if data is None:
            return cls()
        if not isinstance(data, Mapping):
            raise MTAConfigError(f"Expected the `mta` config to be a mapping, got {type(data).__name__}")
        data = _plain(data)
        if isinstance(data.get("defaults"), list):  # a Hydra group file read as it is: its defaults list is Hydra's
            data.pop("defaults")
        sections = {}
        for name, kind in _SECTIONS.items():
            if name in data:
                sections[name] = _build(kind, data.pop(name) or {}, f"mta.{name}")
            elif name in _ON_BY_DEFAULT:
                sections[name] = kind()
        monitor = _build(MonitorConfig, data.pop("monitor", None) or {}, "mta.monitor")
        cfg = _build(cls, data, "mta", sections=sections, monitor=monitor)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Check the shared settings, then each section: its weight, its own ``validate()``, its taps while on.

        (Each key's type was checked against its annotation when the config was read, :meth:`from_dict`.)
        """
        if not all(isinstance(c, str) for c in self.exclude_captions):
            raise MTAConfigError(
                f"Expected `mta.exclude_captions` to be a list of strings, got {self.exclude_captions!r}"
            )
        if self.on_nonfinite not in ("raise", "skip"):
            raise MTAConfigError(f"Expected `mta.on_nonfinite` to be 'raise' or 'skip', got {self.on_nonfinite!r}")
        self.monitor.validate()
        for name, section in self.sections.items():
            value = section.weight
            if not isinstance(value, int | float) or isinstance(value, bool) or value < 0:
                raise MTAConfigError(f"Expected `mta.{name}.weight` to be a number >= 0, got {value!r}")
            if callable(getattr(section, "validate", None)):
                section.validate()
            if self.enabled and section.enabled and callable(getattr(section, "tap_specs", None)):
                section.tap_specs()

    @property
    def active(self) -> bool:
        return self.enabled and any(section.enabled for section in self.sections.values())

    def differences(self, other: MTAConfig) -> list[str]:
        """Dotted keys (``"bla.layer"``) whose values differ between two configs, in field order.

        Tap specs are compared as resolved specs, so ``"m|[0]"`` equals ``{module: m, select: "[0]"}``.

        Example:
            >>> a = MTAConfig.from_dict({"bla": {"tap": "q.{layer}"}, "dca": {"enabled": False}})
            >>> b = MTAConfig.from_dict({"bla": {"tap": "q.{layer}", "layer": 2}, "dca": {"enabled": False}})
            >>> a.differences(b)
            ['bla.layer']
        """
        return _differences(self, other, "")


register_section("bla", BLAConfig, on_by_default=True)
register_section("dca", DCAConfig, on_by_default=True)


def default_mta_node() -> dict[str, Any]:
    """Every ``mta`` key with its dataclass default, sections included: the base of the Hydra group ``conf/mta/``.

    Example:
        >>> node = default_mta_node()
        >>> node["bla"]["layer"], node["dca"]["weight"], node["monitor"]["every_n_steps"]
        (4, 0.01, 0)
    """
    cfg = MTAConfig()
    node = {f.name: dataclasses.asdict(cfg)[f.name] for f in dataclasses.fields(cfg) if f.name != "sections"}
    return {**node, **{name: dataclasses.asdict(section) for name, section in cfg.sections.items()}}


def _plain(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` as a plain dict (an OmegaConf node resolved; omegaconf is imported only for one)."""
    if type(data).__module__.startswith("omegaconf"):
        from omegaconf import DictConfig, OmegaConf

        if isinstance(data, DictConfig):
            return dict(OmegaConf.to_container(data, resolve=True))  # type: ignore[arg-type]
    return dict(data)


def _differences(a: Any, b: Any, prefix: str) -> list[str]:
    from mta_plugin.taps import TapSpec

    if dataclasses.is_dataclass(a) and type(a) is type(b) and not isinstance(a, TapSpec):
        found: list[str] = []
        for f in dataclasses.fields(a):
            if f.metadata.get("section"):  # named sections: keyed `<name>.<field>`, as written in the config
                mine, theirs = getattr(a, f.name), getattr(b, f.name)
                for name in dict.fromkeys([*mine, *theirs]):
                    both = name in mine and name in theirs
                    found += _differences(mine[name], theirs[name], f"{prefix}{name}.") if both else [prefix + name]
                continue
            found += _differences(getattr(a, f.name), getattr(b, f.name), f"{prefix}{f.name}.")
        return found
    key = prefix.rstrip(".")
    if key.endswith("tap"):  # bla.tap, dca.cls_tap, ...: compare what the spec means, not how it is written
        a, b = _coerced(a), _coerced(b)
    return [] if a == b else [key]


def _coerced(value: Any) -> Any:
    from mta_plugin.taps import TapSpec

    try:
        return TapSpec.coerce(value, "tap")
    except MTAError:
        return value


def _build(kind: type, data: Mapping[str, Any], where: str, **fixed: Any) -> Any:
    """``kind(**data, **fixed)`` after checking that every key of ``data`` is a field, of its annotated type."""
    names = {f.name for f in dataclasses.fields(kind) if not f.metadata.get("section")}
    unknown = sorted(set(data) - names)
    if unknown:
        raise MTAConfigError(f"Unknown key(s) {unknown} in `{where}`; expected some of {sorted(names)}")
    hints = typing.get_type_hints(kind)
    for key, value in data.items():
        if key not in fixed:
            check_value(f"{where}.{key}", value, hints[key])
    return kind(**{**data, **fixed})
