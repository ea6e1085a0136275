"""The MTA controller: taps + heads + text targets for one model, with no Lightning in sight.

:class:`MTA` validates everything (tap paths, selectors, dimensions) before it
touches the model, then registers the forward hooks and adds the heads to the
model as one submodule (``model.mta`` by default) so that whatever trains,
syncs and checkpoints the model also trains, syncs and checkpoints the heads.
:meth:`MTA.detach` removes hooks and heads, leaving exactly the bare model;
:meth:`MTA.reattach` puts the same objects back. What each alignment term taps,
builds and computes is its objective's (:mod:`mta_plugin.objectives`); the
controller loops over the enabled ones.

Example (a stack without Lightning):
    >>> from torch import nn
    >>> class Stack(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.qformer = nn.Sequential(nn.Linear(6, 8), nn.Linear(8, 8))
    ...     def forward(self, x):
    ...         return self.qformer(x)
    >>> model = Stack()
    >>> cfg = {"bla": {"tap": "qformer.{layer_index}", "layer": 1, "in_dim": 8}, "dca": {"enabled": False}}
    >>> from mta_plugin.text import HashingTextEncoder
    >>> mta = MTA.attach(model, cfg, text_encoder=HashingTextEncoder(dim=4))
    >>> with mta.step():
    ...     _ = model(torch.randn(3, 6))
    ...     out = mta.compute(captions=["a car", "a bus", "a car"])
    >>> out.loss.requires_grad, out.num_objects
    (True, 3)
    >>> mta.detach(); hasattr(model, "mta")
    False
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from mta_plugin._isolation import preserved_buffers, preserved_rng, seeded_cpu_rng
from mta_plugin.config import MTAConfig
from mta_plugin.counters import MTACounters
from mta_plugin.errors import MTAConfigError, MTAError, MTAWarning, NonFiniteLossError
from mta_plugin.objectives import Objective, StepBatch, dimension_keys, enabled_objectives, registered_objectives
from mta_plugin.optim import OptimizerWatch, clip_apart, param_groups
from mta_plugin.taps import TapSet, TapSpec
from mta_plugin.text.targets import TextTargets

_CONTROLLER_ATTR = "_mta_controller"


class MTAHeads(nn.Module):
    """Container of the training-only heads, one per enabled objective by its name; the one submodule MTA adds."""

    def __init__(self, heads: Mapping[str, nn.Module]) -> None:
        super().__init__()
        for name, head in heads.items():
            self.add_module(name, head)


@dataclass
class AlignmentOutput:
    """Result of :meth:`MTA.compute`: the weighted loss to add, each objective's part, and diagnostics.

    Attributes:
        loss: ``Σ λ·L`` over the enabled objectives (with gradient).
        terms: each objective's unweighted loss ``L`` by objective name, in objective order.
        weights: each objective's λ by name.
        metrics: detached diagnostics named ``<objective>_<what>`` (``bla_cosine``, ``dca_top1``).
        outputs: each objective's own output fields by objective name (DCA: ``dca_empty_rows``,
            ``dca_skipped``).
        num_objects: the captioned objects aligned this step.
        excluded_captions: rows left out because their caption is one of ``mta.exclude_captions``.
        skipped: the step's loss was non-finite and skipped (``mta.on_nonfinite: skip``): ``loss`` is a
            connected zero and ``terms`` is empty.

    An objective's term reads as an attribute (``out.bla``: None where the objective is not computed), and so
    does an output field (``out.dca_empty_rows``).
    """

    loss: torch.Tensor
    terms: dict[str, torch.Tensor] = field(default_factory=dict)
    weights: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, torch.Tensor] = field(default_factory=dict)
    outputs: dict[str, dict[str, Any]] = field(default_factory=dict)
    num_objects: int = 0
    excluded_captions: int = 0
    skipped: bool = False

    def __getattr__(self, name: str) -> Any:
        """``out.<objective>`` (its term, or None) and ``out.<output field>`` (its value this step)."""
        data = self.__dict__
        if "terms" not in data:
            raise AttributeError(name)
        if name in data["terms"]:
            return data["terms"][name]
        for fields in data["outputs"].values():
            if name in fields:
                return fields[name]
        if name in registered_objectives():
            return None
        raise AttributeError(f"`AlignmentOutput` has no term, output field or attribute `{name}`")

    def loss_dict(self, prefix: str = "loss_mta") -> dict[str, torch.Tensor]:
        """The weighted loss terms by name, with gradient: their sum is :attr:`loss`.

        ``{f"{prefix}_bla": λ1·L_BLA, f"{prefix}_dca": λ2·L_DCA}`` (one key per objective), a key only for a
        part that was computed. A step skipped as non-finite gives the connected zero under
        ``prefix`` alone (every head parameter still takes part in the graph, as DDP needs).
        Frameworks that sum every key containing ``loss`` (mmengine's ``parse_losses``) take
        this dict as it is.

        Example:
            >>> out = AlignmentOutput(torch.tensor(2.5), {"bla": torch.tensor(2.0), "dca": torch.tensor(50.0)},
            ...                       weights={"bla": 1.0, "dca": 0.01})
            >>> {k: round(float(v), 4) for k, v in out.loss_dict().items()}
            {'loss_mta_bla': 2.0, 'loss_mta_dca': 0.5}
        """
        if self.skipped:
            return {prefix: self.loss}
        return {f"{prefix}_{name}": self.weights.get(name, 1.0) * value for name, value in self.terms.items()}


def _is_compiled(model: nn.Module) -> bool:
    return getattr(model, "_compiled_call_impl", None) is not None or "_orig_mod" in model._modules


def _compiled_on_tap_paths(model: nn.Module, paths: Sequence[str]) -> str | None:
    """Describe the first compiled module on the way to a tap (root, an ancestor, or the tapped module)."""
    for path in dict.fromkeys(paths):
        parts = path.split(".") if path else []
        for depth in range(len(parts) + 1):
            where = ".".join(parts[:depth])
            try:
                module = model.get_submodule(where)
            except AttributeError:
                break  # a wrong path: TapSet raises its own error naming it
            if _is_compiled(module):
                inner = module._modules.get("_orig_mod")
                how = (
                    f"a torch.compile wrapper (OptimizedModule) around `{type(inner).__name__}`"
                    if inner is not None
                    else f"`{type(module).__name__}.compile()` was called on it"
                )
                return f"`{where or '<root>'}` ({how})"
    return None


class MTA:
    """Taps, heads and text targets attached to one model. Build it with :meth:`attach`.

    The controller owns the lifecycle (attach, detach, reattach, remove), the step (:meth:`step`,
    :meth:`begin_step` / :meth:`end_step`), the checks every objective shares (one row per captioned object,
    ``valid``, ``mta.exclude_captions``), its own counters and the non-finite policy; each enabled
    :class:`~mta_plugin.objectives.Objective` (``objectives``, in registry order: BLA, DCA, then any
    registered one) owns its taps, attach arguments, head, step inputs, loss term, counters, output fields
    and diagnostics. What the optimizer needs is :mod:`mta_plugin.optim`'s.
    """

    def __init__(self) -> None:  # use MTA.attach
        self.model: nn.Module
        self.config: MTAConfig
        self.objectives: list[Objective] = []
        self.taps: TapSet
        self.heads: MTAHeads
        self.stats = MTACounters()
        self._arguments: dict[str, Any] = {}
        self._watch: OptimizerWatch
        self.last_output: AlignmentOutput | None = None  # the latest `compute` result (read by the gradient monitor)

    # ------------------------------------------------------------------ attach
    @classmethod
    def attach(
        cls,
        model: nn.Module,
        config: MTAConfig | Mapping[str, Any],
        probe: Callable[[], Any] | None = None,
        **arguments: Any,
    ) -> MTA:
        """Validate the config against ``model``, register hooks and add the heads.

        Attaching a model that already carries a controller with an equal config
        returns that controller (idempotent; a detached one is re-attached). A
        different config (or another objective argument) is refused with
        :class:`MTAConfigError` naming the keys that differ: the old taps and
        heads would otherwise keep training silently.

        Args:
            model: the user's stack (an ``nn.Module``; a LightningModule works as-is).
            config: an :class:`MTAConfig` or the ``mta`` mapping of a run config.
            probe: a callable running one training-like forward of ``model``; used to
                infer head dimensions left ``None`` in the config.
            **arguments: what an objective takes at attach (its ``attach_arguments``): ``text_encoder=``, BLA's
                frozen encoder (an object with ``encode``/``dim``, or a spec; default ``mta.text_encoder``).
        """
        cfg = MTAConfig.from_dict(config)
        _check_arguments(arguments)
        existing = get_mta(model)
        if existing is not None:
            existing._refuse_other_config(cfg, arguments)
            existing.reattach()
            return existing
        if not cfg.active:
            raise MTAConfigError("MTA is disabled (`mta.enabled: false` or every objective off): nothing to attach")
        if hasattr(model, cfg.attribute):
            raise MTAConfigError(
                f"Expected `{type(model).__name__}` to have no attribute `{cfg.attribute}` (MTA stores its heads "
                "there); set `mta.attribute` to another name"
            )
        self = cls()
        self.model, self.config, self._arguments = model, cfg, dict(arguments)
        self.objectives = enabled_objectives(cfg, self)
        self.stats = MTACounters(objectives={o.name: o.counters for o in self.objectives})
        specs = _tap_specs(self.objectives)
        compiled = _compiled_on_tap_paths(model, [s.module for s in specs.values()])
        if compiled is not None:
            raise MTAError(
                f"Expected MTA to attach before `torch.compile`, but {compiled} is already compiled: forward hooks "
                "added after the first compiled call are silently ignored, so the heads would never see a feature. "
                "HINT: attach first (the MTA callback attaches in `setup`), then compile; or attach to the "
                "uncompiled module (`compiled._orig_mod`)."
            )
        self.taps = TapSet(model, specs)  # resolves every path; raises before any hook exists
        for objective in self.objectives:
            objective.setup(**{k: v for k, v in arguments.items() if k in objective.attach_arguments})
        dims = _head_dimensions(self, probe)
        # the heads' own stream (mta.seed), on the CPU: the user's data order and initialisation stay theirs
        with seeded_cpu_rng(cfg.seed), torch.device("cpu"):
            self.heads = self._build_heads(dims)
        self._watch = OptimizerWatch(model, list(self.heads.parameters()))
        try:
            self._place_heads()
            self.taps.attach()
            object.__setattr__(model, _CONTROLLER_ATTR, self)
        except Exception:
            self.detach()
            raise
        return self

    @property
    def text(self) -> TextTargets | None:
        """The text targets of the first objective that has some (BLA's), or None."""
        return next((o.text for o in self.objectives if getattr(o, "text", None) is not None), None)

    def _refuse_other_config(self, cfg: MTAConfig, arguments: Mapping[str, Any]) -> None:
        """Raise unless ``cfg`` (and the objective arguments given) equal what this controller was built with."""
        differ = self.config.differences(cfg)
        for objective in self.objectives:
            differ += [f"{k} (argument)" for k in objective.differing_arguments(self._arguments, arguments)]
        if differ:
            raise MTAConfigError(
                f"Expected the config of a second `MTA.attach` on `{type(self.model).__name__}` to equal the attached "
                f"one, but {', '.join(f'`{k}`' for k in differ)} differ: the model keeps its first taps and heads. "
                "HINT: call `get_mta(model).remove()` first (it drops the old heads; build the optimizer again "
                "afterwards), then attach with the new config."
            )

    def _build_heads(self, dims: dict[str, int]) -> MTAHeads:
        built = {}
        for objective in self.objectives:  # a loop, not a comprehension: warnings keep their stacklevel
            built[objective.name] = objective.build_head({k: dims[k] for k in objective.dimensions})
        heads = MTAHeads(built)  # built on the CPU (see seeded_cpu_rng), then moved
        param = next((p for p in self.model.parameters()), None)
        if param is not None:
            heads.to(device=param.device)
        return heads

    def _place_heads(self) -> None:
        setattr(self.model, self.config.attribute, self.heads)

    # ------------------------------------------------------------- lifecycle
    @property
    def attached(self) -> bool:
        return self.taps.attached

    def detach(self) -> None:
        """Remove every hook and the heads: the model is exactly the bare model again."""
        self._watch.close()
        self.taps.detach()
        attr = self.config.attribute
        if getattr(self.model, attr, None) is self.heads:
            delattr(self.model, attr)

    def reattach(self) -> None:
        """Undo :meth:`detach` with the very same head objects (optimizers keep working)."""
        if self.attached:
            return
        compiled = _compiled_on_tap_paths(self.model, [t.spec.module for t in self.taps])
        if compiled is not None:
            warnings.warn(
                f"Re-attaching MTA hooks while {compiled} is compiled: hooks added after the first compiled call "
                "are ignored by torch.compile (the heads would see nothing from a compiled forward).",
                MTAWarning,
                stacklevel=2,
            )
        self._place_heads()
        self.taps.attach()

    def remove(self) -> None:
        """Detach for good: also forget the controller, so a new :meth:`attach` starts afresh."""
        self.detach()
        if getattr(self.model, _CONTROLLER_ATTR, None) is self:
            object.__delattr__(self.model, _CONTROLLER_ATTR)

    @contextmanager
    def detached(self) -> Iterator[nn.Module]:
        """The bare model for the duration of the block; restored afterwards, also on error."""
        was_attached = self.attached
        self.detach()
        try:
            yield self.model
        finally:
            if was_attached:
                self.reattach()

    @contextmanager
    def step(self) -> Iterator[MTA]:
        """Capture the taps for one training step (the Lightning callback does this for you)."""
        self.last_output = None
        try:
            with self.taps.step():
                yield self
        finally:
            self._release_last_output()

    def begin_step(self) -> None:
        """Start capturing for one training step (what :meth:`step` does on entry; for callbacks)."""
        self.last_output = None  # a step that does not call compute leaves no stale terms
        self.taps.arm()

    def end_step(self) -> None:
        """Stop capturing and drop every captured tensor (what :meth:`step` does on exit, also on error)."""
        self.taps.disarm()
        self._release_last_output()

    def _release_last_output(self) -> None:
        """Keep ``last_output``'s values after the step, without its graph (nothing of a step's graph outlives it;
        a ``copy.deepcopy`` of the model then still works)."""
        out = self.last_output
        if out is not None:
            self.last_output = dataclasses.replace(
                out, loss=_detached(out.loss), terms=_detached(out.terms), metrics=_detached(out.metrics),
                outputs={name: _detached(fields) for name, fields in out.outputs.items()},
            )

    # ------------------------------------------------------------ optimizer
    def parameters(self) -> Iterator[nn.Parameter]:
        """The heads' parameters: give them to the optimizer (``model.parameters()`` after attach includes them)."""
        return self.heads.parameters()

    def clip_grad_norm_(
        self, max_norm: float, parameters: Iterable[nn.Parameter] | None = None, norm_type: float = 2.0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Clip the model's gradients (``parameters``, default the model's, heads left out) exactly as the bare
        model's would be, then the heads' alone, each by its own norm (:func:`mta_plugin.optim.clip_apart`).

        ``torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)`` after attach would take one norm over
        the stack *and* the heads: even with ``λ1 = λ2 = 0`` the stack would not train as without MTA.

        Returns:
            The total norms before clipping: (stack, heads).
        """
        source = self.model.parameters() if parameters is None else parameters
        return clip_apart(source, self.heads.parameters(), max_norm, norm_type)

    # --------------------------------------------------------------- compute
    def compute(
        self,
        captions: Sequence[str] | None = None,
        text_embeddings: torch.Tensor | None = None,
        query_index: torch.Tensor | None = None,
        caption_mask: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        **inputs: Any,
    ) -> AlignmentOutput:
        """Build ``λ1·L_BLA + λ2·L_DCA`` (``Σ λ·L`` over the enabled objectives) from this step's captures and targets.

        Args:
            captions: the GT caption of each captioned object (row order of the
                caption head's batch). Not needed when ``text_embeddings`` is given.
            text_embeddings: ``[M, text_dim]`` precomputed targets, instead of captions.
            query_index: which detection query each captioned object is: ``[M, 2]``
                (batch, query) for ``[B, Q, C]`` outputs, or ``[M]`` for ``[N, C]``.
            caption_mask: ``[M, T]`` True at the logits positions of each caption's tokens.
            valid: optional ``[M]`` bool, False for padded/repeated rows to leave out.
            **inputs: the step inputs an enabled objective declares (its ``step_inputs``).
        """
        self.stats.steps += 1
        self._watch.check_and_warn(stacklevel=3)
        device = next(self.heads.parameters()).device
        batch = StepBatch.gather(self.objectives, self.config.exclude_captions, device, captions, text_embeddings,
                                 query_index, caption_mask, valid, inputs)
        parts = {o.name: o.compute(batch) for o in self.objectives}
        num = int(batch.keep.sum())
        self.stats.empty_steps += int(num == 0)
        self.stats.excluded_captions += batch.excluded
        weights = {o.name: o.weight for o in self.objectives}
        result = AlignmentOutput(
            sum(weights[k] * part.loss for k, part in parts.items()), {k: part.loss for k, part in parts.items()},
            weights, {k: v for part in parts.values() for k, v in part.metrics.items()},
            {k: part.outputs for k, part in parts.items()}, num, batch.excluded,
        )
        self.last_output = self._check_finite(result)
        self.taps.release()  # the heads' graphs hold what they need: no capture (logits!) lives through the backward
        return self.last_output

    def _check_finite(self, result: AlignmentOutput) -> AlignmentOutput:
        if bool(torch.isfinite(result.loss.detach())):
            return result
        if self.config.on_nonfinite == "raise":
            parts = ", ".join(f"{name}={_item(result.terms.get(name))}" for name in self.config.sections)
            raise NonFiniteLossError(
                f"Non-finite alignment loss ({parts}). "
                "HINT: set `mta.on_nonfinite: skip` to skip such steps (they are counted and logged)."
            )
        self.stats.skipped_nonfinite += 1
        zero = sum(p.sum() for p in self.heads.parameters()) * 0.0
        return AlignmentOutput(zero, num_objects=result.num_objects, excluded_captions=result.excluded_captions,
                               skipped=True)

    def diagnostics(self, out: AlignmentOutput) -> dict[str, torch.Tensor | float]:
        """What to log beside the loss for one :meth:`compute` result: detached, no name contains ``loss``.

        The unweighted parts (``bla``, ``dca``: one per objective), the heads' metrics (``bla_cosine``,
        ``dca_top1``), ``num_objects``, ``skipped_nonfinite``, ``excluded_captions`` when
        ``mta.exclude_captions`` is set, then each objective's own (DCA: ``dca_empty_rows``,
        ``dca_skipped_steps``). Counts are floats. Every framework logs this same dict: the Lightning mixin under
        ``mta.log_prefix``, the mmengine wrapper as ``mta_<name>`` (names without ``loss``, so ``parse_losses``
        logs them without summing).
        """
        values: dict[str, torch.Tensor | float] = {name: term.detach() for name, term in out.terms.items()}
        values.update({key: value.detach() for key, value in out.metrics.items()})
        values["num_objects"] = float(out.num_objects)
        values["skipped_nonfinite"] = float(self.stats.skipped_nonfinite)
        if self.config.exclude_captions:
            values["excluded_captions"] = float(out.excluded_captions)
        for objective in self.objectives:
            values.update(objective.diagnostics(out))
        return values

    def state_dict(self) -> dict[str, int]:
        """The controller's own state: its counters and its objectives' (:class:`~mta_plugin.counters.MTACounters`),
        one flat dict. The heads' weights are the model's (``model.state_dict()``, keys ``mta.*``)."""
        return self.stats.state_dict()

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Restore counters saved by :meth:`state_dict`."""
        self.stats.load_state_dict(state)


def optimizer_param_groups(
    model: nn.Module,
    lr: float | None = None,
    weight_decay: float | None = None,
    params: Iterable[nn.Parameter] | None = None,
) -> list[dict[str, Any]]:
    """Optimizer parameter groups for ``model``: its own trainable parameters, then the MTA heads.

    Only the hyper-parameters you give are written into the groups; every other one
    is the optimizer's own default (AdamW's ``weight_decay=0.01`` stays 0.01). So with
    MTA off, ``AdamW(optimizer_param_groups(model, lr=lr), lr=lr)`` trains exactly
    like ``AdamW(model.parameters(), lr=lr)``. The heads' group (``name: "mta"``)
    takes ``mta.lr`` / ``mta.weight_decay`` when they are set, else the same values
    as the model's group.

    Args:
        model: the user's model, with or without an attached controller.
        lr: learning rate of the model's group (optional: the optimizer's ``lr`` otherwise).
        weight_decay: weight decay of the model's group (optional: the optimizer's default otherwise).
        params: the model parameters to train (default: every trainable parameter of ``model``);
            head parameters are moved out of it into their own group.

    Example:
        >>> net = nn.Linear(2, 2)
        >>> [sorted(g) for g in optimizer_param_groups(net, lr=0.1)]
        [['lr', 'params']]
    """
    given = {k: v for k, v in (("lr", lr), ("weight_decay", weight_decay)) if v is not None}
    mta = get_mta(model)
    heads = [] if mta is None else list(mta.parameters())
    own = {} if mta is None else {k: v for k, v in (("lr", mta.config.lr), ("weight_decay", mta.config.weight_decay))
                                  if v is not None}
    return param_groups(params if params is not None else model.parameters(), heads, given, own)


def get_mta(model: nn.Module) -> MTA | None:
    """The controller attached to ``model`` (also after :meth:`MTA.detach`), or None."""
    found = getattr(model, _CONTROLLER_ATTR, None)
    return found if isinstance(found, MTA) else None


def _tap_specs(objectives: Sequence[Objective]) -> dict[str, TapSpec]:
    """Every objective's taps by tap name, refusing a name used twice."""
    specs: dict[str, TapSpec] = {}
    for objective in objectives:
        own = objective.tap_specs()
        clash = sorted(set(own) & set(specs))
        if clash:
            raise MTAConfigError(f"Expected tap names unique across objectives, but `{objective.name}` reuses {clash}")
        specs.update(own)
    return specs


def _head_dimensions(mta: MTA, probe: Callable[[], Any] | None) -> dict[str, int]:
    """The head widths: as configured, the missing ones read from one ``probe`` forward."""
    dims: dict[str, int | None] = {}
    for objective in mta.objectives:
        dims.update(objective.configured_dimensions())
    needed = {k for k, v in dims.items() if v is None}
    if needed:
        if probe is None:
            keys = ", ".join(f"`{key}`" for key in dimension_keys(mta.config))
            raise MTAConfigError(
                f"Cannot infer head dimensions {sorted(needed)}: set them in the config ({keys}) "
                "or give a probe (a LightningModule method `mta_probe_forward` or `example_input_array`)"
            )
        dims.update({k: v for k, v in _probe(mta, probe).items() if k in needed})
        missing = sorted(k for k in needed if dims[k] is None)
        if missing:
            raise MTAConfigError(f"Cannot infer head dimensions {missing}: the probe forward gave none of them")
    return {k: int(v) for k, v in dims.items() if v is not None}


def _probe(mta: MTA, probe: Callable[[], Any]) -> dict[str, int]:
    """Run ``probe`` once with the hooks on and read the widths; RNG streams and buffers are restored after."""
    mta.taps.attach()
    try:
        with preserved_rng(), preserved_buffers(mta.model), mta.taps.step(), torch.enable_grad():
            probe()
            got: dict[str, int] = {}
            for objective in mta.objectives:
                got.update(objective.probe_dimensions())
    finally:
        mta.taps.detach()
    return got


def _check_arguments(arguments: Mapping[str, Any]) -> None:
    """Refuse an attach argument that no registered objective takes (a typo would vanish silently)."""
    known = {k for kind in registered_objectives().values() for k in kind.attach_arguments}
    unknown = sorted(set(arguments) - known)
    if unknown:
        raise MTAConfigError(
            f"Expected `MTA.attach` arguments that an objective takes ({sorted(known)}), got unknown {unknown}"
        )


def _detached(value: Any) -> Any:
    """Tensors detached: one tensor, or the values of a dict (others left as they are)."""
    if isinstance(value, dict):
        return {k: _detached(v) for k, v in value.items()}
    return value.detach() if isinstance(value, torch.Tensor) else value


def _item(x: torch.Tensor | None) -> str:
    return "n/a" if x is None else f"{x.detach().float().item():.4g}"
