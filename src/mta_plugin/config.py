"""Typed MTA configuration, built from a plain dict or an OmegaConf node.

The same keys appear under ``mta:`` in the Hydra configs (``conf/mta/*.yaml``).
Unknown keys are errors (a typo never vanishes silently).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from mta_plugin.errors import MTAConfigError, MTAError
from mta_plugin.losses import check_objective
from mta_plugin.taps import TapSpec

# TOD3Cap's caption for an object without one (its loader's fallback; the released JSON has such records)
TOD3CAP_FALLBACK_CAPTIONS = ("The object is ignored",)
CAPTION_PROJECTION_CHOICES = ("auto", "output_embedding", "low_rank")


@dataclass
class BLAConfig:
    """BLA settings. ``tap.module`` may contain ``{layer}`` (1-based ℓ) or ``{layer_index}`` (ℓ − 1)."""

    enabled: bool = True
    weight: float = 1.0
    tap: Any = None
    layer: int = 4
    objective: str = "mse"
    in_dim: int | None = None
    hidden_dim: int | None = None
    num_layers: int = 2
    temperature_init: float = 0.07
    # choices the paper leaves open, set by the mechanism (see mta_plugin.heads.bla): a parameter-free layer norm
    # of q_ℓ before Φ^Q, and Φ^Q's last layer zero-initialised for mse (first L_BLA = ||T||², no early gradient)
    input_norm: str = "layernorm"
    init: str = "auto"
    # a negative control of the mechanism (mta_plugin.objectives.bla.BLA_CONTROLS): none | permuted_targets |
    # stop_gradient
    control: str = "none"

    def tap_spec(self) -> TapSpec:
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
    """DCA settings: three taps (class scores, box codes, caption logits) and the head's shape."""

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
    # Φ^cap sees the LM vocabulary (V = 32,000 .. 128,256). auto: through the LM's frozen output embedding
    # W_out [V, H] (found from the caption tap's module, or `output_embedding`), else low_rank with a warning
    caption_projection: str = "auto"
    output_embedding: str | None = None  # dotted parameter path relative to the model, e.g. `llm.lm_head.weight`
    # low_rank only: a factorised first layer V → r, hidden width D
    caption_rank: int | None = 64
    caption_hidden_dim: int | None = None
    caption_norm: str = "layernorm"
    # warn once when caption_mask covers the last logits position of every row (the usual off-by-one)
    check_caption_mask: bool = True

    def check_caption_projection(self) -> None:
        """Raise :class:`MTAConfigError` for a bad ``caption_projection`` / ``output_embedding`` pair."""
        if self.caption_projection not in CAPTION_PROJECTION_CHOICES:
            raise MTAConfigError(
                f"Expected `mta.dca.caption_projection` to be one of {CAPTION_PROJECTION_CHOICES}, got "
                f"{self.caption_projection!r}"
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
        for name, value, low in (("every_n_steps", self.every_n_steps, 0), ("depth", self.depth, 1),
                                 ("max_history", self.max_history, 1)):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise MTAConfigError(f"Expected `mta.monitor.{name}` to be an int >= {low}, got {value!r}")
        if self.groups is not None and (
            not isinstance(self.groups, list | tuple) or not all(isinstance(g, str) for g in self.groups)
        ):
            raise MTAConfigError(
                f"Expected `mta.monitor.groups` to be null or a list of module paths, got {self.groups!r}"
            )


@dataclass
class MTAConfig:
    """Top-level MTA settings (the ``mta:`` block of a run config).

    Example:
        >>> cfg = MTAConfig.from_dict({"bla": {"tap": "qformer.3|[:, 0]"}, "dca": {"enabled": False}})
        >>> cfg.bla.tap_spec(), cfg.dca.enabled
        (TapSpec(module='qformer.3', select='[:, 0]', call=None), False)
    """

    enabled: bool = True
    bla: BLAConfig = field(default_factory=BLAConfig)
    dca: DCAConfig = field(default_factory=DCAConfig)
    text_encoder: Any = None
    text_cache_dir: str | None = None
    on_nonfinite: str = "raise"
    lr: float | None = None
    weight_decay: float | None = None
    log_prefix: str = "train/mta"
    # captions that are no description (TOD3Cap's fallback for objects without one): rows whose GT caption is one
    # of these are left out of BLA and DCA, counted and logged; compared after strip, casefold and a final "."
    exclude_captions: list[str] = field(default_factory=lambda: list(TOD3CAP_FALLBACK_CAPTIONS))
    attribute: str = "mta"
    # the heads initialise from their own CPU stream seeded with this, never from the global one
    seed: int = 0
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    # the sections of registered objectives beyond BLA and DCA, by name (`mta.<name>` in a run config): an
    # objective is on when its section is given and enabled (see mta_plugin.objectives.register_objective)
    objectives: dict[str, Any] = field(default_factory=dict, metadata={"section": True})

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | MTAConfig | None) -> MTAConfig:
        if isinstance(data, MTAConfig):
            return data
        if data is None:
            return cls()
        try:
            from omegaconf import DictConfig, OmegaConf

            if isinstance(data, DictConfig):
                data = OmegaConf.to_container(data, resolve=True)
        except ImportError:  # pragma: no cover - omegaconf is a core dependency
            pass
        if not isinstance(data, Mapping):
            raise MTAConfigError(f"Expected the `mta` config to be a mapping, got {type(data).__name__}")
        data = dict(data)
        bla = _build(BLAConfig, data.pop("bla", None) or {}, "mta.bla")
        dca = _build(DCAConfig, data.pop("dca", None) or {}, "mta.dca")
        monitor = _build(MonitorConfig, data.pop("monitor", None) or {}, "mta.monitor")
        from mta_plugin.objectives.registry import registered_objectives

        objectives = {
            name: _build(kind.config_class, data.pop(name) or {}, f"mta.{name}")
            for name, kind in registered_objectives().items()
            if name not in ("bla", "dca") and name in data
        }
        cfg = _build(cls, data, "mta", bla=bla, dca=dca, monitor=monitor, objectives=objectives)
        cfg.validate()
        return cfg

    def sections(self) -> dict[str, Any]:
        """Every objective's section by name, enabled or not: ``bla``, ``dca``, then :attr:`objectives`."""
        return {"bla": self.bla, "dca": self.dca, **self.objectives}

    def validate(self) -> None:
        if not isinstance(self.exclude_captions, list | tuple) or not all(
            isinstance(c, str) for c in self.exclude_captions
        ):
            raise MTAConfigError(
                f"Expected `mta.exclude_captions` to be a list of strings, got {self.exclude_captions!r}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise MTAConfigError(f"Expected `mta.seed` to be an int, got {self.seed!r}")
        if self.on_nonfinite not in ("raise", "skip"):
            raise MTAConfigError(f"Expected `mta.on_nonfinite` to be 'raise' or 'skip', got {self.on_nonfinite!r}")
        self.monitor.validate()
        check_objective(self.bla.objective, "mta.bla.objective")
        from mta_plugin.heads.bla import check_bla_options

        check_bla_options(self.bla.input_norm, self.bla.init, self.bla.objective, "mta.bla", self.bla.control)
        check_objective(self.dca.objective, "mta.dca.objective")
        self.dca.check_caption_projection()
        for name, section in self.sections().items():
            value = section.weight
            if not isinstance(value, int | float) or value < 0:
                raise MTAConfigError(f"Expected `mta.{name}.weight` to be a number >= 0, got {value!r}")
        if self.enabled and self.bla.enabled:
            self.bla.tap_spec()
        if self.enabled and self.dca.enabled:
            self.dca.tap_specs()
        for section in self.objectives.values():
            check = getattr(section, "validate", None)
            if callable(check):
                check()

    @property
    def active(self) -> bool:
        return self.enabled and any(section.enabled for section in self.sections().values())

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


def _differences(a: Any, b: Any, prefix: str) -> list[str]:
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
    try:
        return TapSpec.coerce(value, "tap")
    except MTAError:
        return value


def _build(kind: type, data: Mapping[str, Any], where: str, **fixed: Any) -> Any:
    names = {f.name for f in dataclasses.fields(kind) if not f.metadata.get("section")}
    unknown = sorted(set(data) - names)
    if unknown:
        raise MTAConfigError(f"Unknown key(s) {unknown} in `{where}`; expected some of {sorted(names)}")
    return kind(**{**data, **fixed})
