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
import weakref
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn
from torch.optim.optimizer import register_optimizer_step_post_hook

from mta_plugin._isolation import preserved_buffers, preserved_rng, seeded_cpu_rng
from mta_plugin.config import MTAConfig
from mta_plugin.counters import MTACounters
from mta_plugin.errors import MTAConfigError, MTAError, MTAWarning, NonFiniteLossError, ShapeError
from mta_plugin.objectives import Objective, StepBatch, dimension_keys, enabled_objectives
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
    """Result of :meth:`MTA.compute`: the weighted loss to add, its parts and diagnostics.

    ``terms`` holds every objective's unweighted loss by name, in objective order; ``bla`` and ``dca`` are
    the paper's two of them (None where not computed).
    """

    loss: torch.Tensor
    bla: torch.Tensor | None = None
    dca: torch.Tensor | None = None
    num_objects: int = 0
    skipped: bool = False
    metrics: dict[str, torch.Tensor] = field(default_factory=dict)
    dca_empty_rows: int = 0
    dca_skipped: bool = False
    excluded_captions: int = 0
    weights: dict[str, float] = field(default_factory=dict)  # the λ of each part in `loss`, by name
    terms: dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        given = {name: value for name, value in (("bla", self.bla), ("dca", self.dca)) if value is not None}
        self.terms = {**given, **self.terms}
        self.bla, self.dca = self.terms.get("bla"), self.terms.get("dca")

    def loss_dict(self, prefix: str = "loss_mta") -> dict[str, torch.Tensor]:
        """The weighted loss terms by name, with gradient: their sum is :attr:`loss`.

        ``{f"{prefix}_bla": λ1·L_BLA, f"{prefix}_dca": λ2·L_DCA}`` (one key per objective), a key only for a
        part that was computed. A step skipped as non-finite gives the connected zero under
        ``prefix`` alone (every head parameter still takes part in the graph, as DDP needs).
        Frameworks that sum every key containing ``loss`` (mmengine's ``parse_losses``) take
        this dict as it is.

        Example:
            >>> out = AlignmentOutput(torch.tensor(2.5), torch.tensor(2.0), torch.tensor(50.0),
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

    The controller owns the lifecycle (attach, detach, reattach, remove), the optimizer watch, the step
    (:meth:`step`, :meth:`begin_step` / :meth:`end_step`), the checks every objective shares (one row per
    captioned object, ``valid``, ``mta.exclude_captions``) and the non-finite policy; each enabled
    :class:`~mta_plugin.objectives.Objective` (``objectives``, in registry order: BLA, DCA, then any
    registered one) owns its taps, head, inputs, loss term and diagnostics.
    """

    def __init__(self) -> None:  # use MTA.attach
        self.model: nn.Module
        self.config: MTAConfig
        self.objectives: list[Objective] = []
        self.taps: TapSet
        self.heads: MTAHeads
        self.stats = MTACounters()
        self._text_arg: Any = None
        self._watch: _OptimizerWatch | None = None
        self._watch_finished = False
        self.last_output: AlignmentOutput | None = None  # the latest `compute` result (read by the gradient monitor)

    # ------------------------------------------------------------------ attach
    @classmethod
    def attach(
        cls,
        model: nn.Module,
        config: MTAConfig | Mapping[str, Any],
        text_encoder: Any = None,
        probe: Callable[[], Any] | None = None,
    ) -> MTA:
        """Validate the config against ``model``, register hooks and add the heads.

        Attaching a model that already carries a controller with an equal config
        returns that controller (idempotent; a detached one is re-attached). A
        different config (or another text encoder) is refused with
        :class:`MTAConfigError` naming the keys that differ: the old taps and
        heads would otherwise keep training silently.

        Args:
            model: the user's stack (an ``nn.Module``; a LightningModule works as-is).
            config: an :class:`MTAConfig` or the ``mta`` mapping of a run config.
            text_encoder: a frozen encoder with ``encode``/``dim``; default from ``config.text_encoder``.
            probe: a callable running one training-like forward of ``model``; used to
                infer head dimensions left ``None`` in the config.
        """
        cfg = MTAConfig.from_dict(config)
        existing = get_mta(model)
        if existing is not None:
            existing._refuse_other_config(cfg, text_encoder)
            existing.reattach()
            return existing
        if not cfg.active:
            raise MTAConfigError("MTA is disabled (`mta.enabled: false` or both heads off): nothing to attach")
        if hasattr(model, cfg.attribute):
            raise MTAConfigError(
                f"Expected `{type(model).__name__}` to have no attribute `{cfg.attribute}` (MTA stores its heads "
                "there); set `mta.attribute` to another name"
            )
        self = cls()
        self.model, self.config, self._text_arg = model, cfg, text_encoder
        self.objectives = enabled_objectives(cfg, self)
        specs: dict[str, TapSpec] = {}
        for objective in self.objectives:
            own = objective.tap_specs()
            clash = sorted(set(own) & set(specs))
            if clash:
                raise MTAConfigError(
                    f"Expected tap names unique across objectives, but `{objective.name}` reuses {clash}"
                )
            specs.update(own)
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
            objective.setup(text_encoder)
        dims = self._dimensions(probe)
        # the heads' own stream (mta.seed), on the CPU: the user's data order and initialisation stay theirs
        with seeded_cpu_rng(cfg.seed), torch.device("cpu"):
            self.heads = self._build_heads(dims)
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
        """The text targets an objective encodes captions with (BLA's), or None."""
        return next((o.text for o in self.objectives if getattr(o, "text", None) is not None), None)

    def _refuse_other_config(self, cfg: MTAConfig, text_encoder: Any) -> None:
        """Raise unless ``cfg`` (and ``text_encoder``, when given) equal what this controller was built with."""
        differ = self.config.differences(cfg)
        if text_encoder is not None and not _same_encoder(text_encoder, self._text_arg):
            differ.append("text_encoder (argument)")
        if differ:
            raise MTAConfigError(
                f"Expected the config of a second `MTA.attach` on `{type(self.model).__name__}` to equal the attached "
                f"one, but {', '.join(f'`{k}`' for k in differ)} differ: the model keeps its first taps and heads. "
                "HINT: call `get_mta(model).remove()` first (it drops the old heads; build the optimizer again "
                "afterwards), then attach with the new config."
            )

    def _dimensions(self, probe: Callable[[], Any] | None) -> dict[str, int]:
        dims: dict[str, int | None] = {}
        for objective in self.objectives:
            dims.update(objective.configured_dimensions())
        needed = {k for k, v in dims.items() if v is None}
        if needed:
            if probe is None:
                keys = ", ".join(f"`{key}`" for key in dimension_keys(self.config))
                raise MTAConfigError(
                    f"Cannot infer head dimensions {sorted(needed)}: set them in the config ({keys}) "
                    "or give a probe (a LightningModule method `mta_probe_forward` or `example_input_array`)"
                )
            dims.update({k: v for k, v in self._probe(probe).items() if k in needed})
            missing = sorted(k for k in needed if dims[k] is None)
            if missing:
                raise MTAConfigError(f"Cannot infer head dimensions {missing}: the probe forward gave none of them")
        return {k: int(v) for k, v in dims.items() if v is not None}

    def _probe(self, probe: Callable[[], Any]) -> dict[str, int]:
        """Run ``probe`` once with the hooks on and read the widths; RNG streams and buffers are restored after."""
        self.taps.attach()
        try:
            with preserved_rng(), preserved_buffers(self.model), self.taps.step(), torch.enable_grad():
                probe()
                got: dict[str, int] = {}
                for objective in self.objectives:
                    got.update(objective.probe_dimensions())
        finally:
            self.taps.detach()
        return got

    def _build_heads(self, dims: dict[str, int]) -> MTAHeads:
        built = {}
        for objective in self.objectives:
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
        self._close_watch()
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
        if out is None:
            return
        detach = lambda t: t.detach() if isinstance(t, torch.Tensor) else t  # noqa: E731
        self.last_output = dataclasses.replace(
            out, loss=detach(out.loss), bla=detach(out.bla), dca=detach(out.dca),
            metrics={k: detach(v) for k, v in out.metrics.items()}, terms={k: detach(v) for k, v in out.terms.items()},
        )

    def parameters(self) -> Iterator[nn.Parameter]:
        """The heads' parameters: give them to the optimizer (``model.parameters()`` after attach includes them)."""
        return self.heads.parameters()

    def clip_grad_norm_(
        self, max_norm: float, parameters: Iterable[nn.Parameter] | None = None, norm_type: float = 2.0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Clip the model's gradients and the heads' gradients by norm, each on its own.

        ``torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)`` after attach would take one
        norm over the stack *and* the heads: the heads' gradient then changes how hard the stack is
        clipped, and even with ``λ1 = λ2 = 0`` the stack would not train as it does without MTA
        (the norm is summed over a longer list). Here the stack's parameters (``parameters``, default
        every parameter of the model, heads left out) are clipped exactly as the bare model's
        would be, then the heads alone, with the same ``max_norm``.

        Returns:
            The total norms before clipping: (stack, heads).
        """
        head_ids = {id(p) for p in self.heads.parameters()}
        source = self.model.parameters() if parameters is None else parameters
        stack = [p for p in source if id(p) not in head_ids]
        heads = [p for p in self.heads.parameters()]
        stack_norm = torch.nn.utils.clip_grad_norm_(stack, max_norm, norm_type=norm_type)
        heads_norm = torch.nn.utils.clip_grad_norm_(heads, max_norm, norm_type=norm_type)
        return stack_norm, heads_norm

    # ------------------------------------------------------ optimizer watch
    def _watch_optimizer(self) -> None:
        """Warn once if an optimizer step updates the model but none of the heads (called from :meth:`compute`)."""
        if self._watch_finished:
            return
        if self._watch is None:
            self._watch = _OptimizerWatch(self.model, list(self.heads.parameters()))
        message = self._watch.check()
        if self._watch.done:
            self._close_watch()
            self._watch_finished = True
        if message is not None:
            warnings.warn(message, MTAWarning, stacklevel=3)

    def _close_watch(self) -> None:
        if self._watch is not None:
            self._watch.close()
            self._watch = None

    # --------------------------------------------------------------- compute
    def compute(
        self,
        captions: Sequence[str] | None = None,
        text_embeddings: torch.Tensor | None = None,
        query_index: torch.Tensor | None = None,
        caption_mask: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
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
        """
        self.stats.steps += 1
        self._watch_optimizer()
        result = self._compute(captions, text_embeddings, query_index, caption_mask, valid)
        # the heads' graph holds what their backward needs: the slots need not keep the captured tensors (the
        # caption logits [M, T, V] among them) alive through the backward (docs/performance.md)
        self.taps.release()
        return result

    def _compute(
        self,
        captions: Sequence[str] | None,
        text_embeddings: torch.Tensor | None,
        query_index: torch.Tensor | None,
        caption_mask: torch.Tensor | None,
        valid: torch.Tensor | None,
    ) -> AlignmentOutput:
        rows = self._rows(captions, text_embeddings, query_index, caption_mask)
        keep = self._keep_mask(valid, rows)
        keep, excluded = self._exclude_captions(keep, captions)
        batch = StepBatch(captions, text_embeddings, query_index, caption_mask, rows, keep)
        terms: dict[str, torch.Tensor] = {}
        metrics: dict[str, torch.Tensor] = {}
        fields: dict[str, Any] = {}
        for objective in self.objectives:
            term = objective.compute(batch)
            terms[objective.name] = term.loss
            metrics.update(term.metrics)
            fields.update(term.fields)
        num = int(keep.sum()) if keep.dtype == torch.bool else rows
        if num == 0:
            self.stats.empty_steps += 1
        weights = {o.name: o.weight for o in self.objectives}
        total = sum(weights[k] * v for k, v in terms.items())
        result = AlignmentOutput(total, num_objects=num, metrics=metrics, excluded_captions=excluded,
                                 weights=weights, terms=terms, **fields)
        self.last_output = self._check_finite(result)
        return self.last_output

    def _exclude_captions(self, keep: torch.Tensor, captions: Sequence[str] | None) -> tuple[torch.Tensor, int]:
        """Leave out the rows whose caption is one of ``mta.exclude_captions`` (not a description); count them."""
        if not self.config.exclude_captions or captions is None:
            return keep, 0
        excluded = {_caption_key(c) for c in self.config.exclude_captions}
        flags = torch.tensor([_caption_key(c) in excluded for c in captions], dtype=torch.bool, device=keep.device)
        count = int((keep & flags).sum())
        self.stats.excluded_captions += count
        return keep & ~flags, count

    def _rows(self, captions, text_embeddings, query_index, caption_mask) -> int:
        counts = {}
        if captions is not None:
            counts["captions"] = len(captions)
        if text_embeddings is not None:
            counts["text_embeddings"] = int(text_embeddings.shape[0])
        if query_index is not None:
            counts["query_index"] = int(query_index.shape[0])
        if caption_mask is not None:
            counts["caption_mask"] = int(caption_mask.shape[0])
        for objective in self.objectives:
            counts.update(objective.rows())
        if len(set(counts.values())) > 1:
            raise ShapeError(
                "Expected one row per captioned object everywhere, got "
                + ", ".join(f"{k}={v}" for k, v in counts.items())
            )
        if not counts:
            raise MTAError("Expected at least one target (captions, query_index, caption_mask), got none")
        return next(iter(counts.values()))

    def _keep_mask(self, valid: torch.Tensor | None, rows: int) -> torch.Tensor:
        device = next(self.heads.parameters()).device
        if valid is None:
            return torch.ones(rows, dtype=torch.bool, device=device)
        if valid.shape != (rows,) or valid.dtype != torch.bool:
            raise ShapeError(
                f"Expected `valid` to be a bool tensor of shape [{rows}], got {valid.dtype} {tuple(valid.shape)}"
            )
        return valid.to(device)

    def _check_finite(self, result: AlignmentOutput) -> AlignmentOutput:
        if bool(torch.isfinite(result.loss.detach())):
            return result
        if self.config.on_nonfinite == "raise":
            parts = ", ".join(f"{name}={_item(result.terms.get(name))}" for name in self.config.sections())
            raise NonFiniteLossError(
                f"Non-finite alignment loss ({parts}). "
                "HINT: set `mta.on_nonfinite: skip` to skip such steps (they are counted and logged)."
            )
        self.stats.skipped_nonfinite += 1
        zero = sum(p.sum() for p in self.heads.parameters()) * 0.0
        excluded = result.excluded_captions
        return AlignmentOutput(zero, None, None, result.num_objects, True, {}, excluded_captions=excluded)

    def diagnostics(self, out: AlignmentOutput) -> dict[str, torch.Tensor | float]:
        """What to log beside the loss for one :meth:`compute` result: detached, no name contains ``loss``.

        The unweighted parts (``bla``, ``dca``: one per objective), the heads' metrics (``bla_cosine``,
        ``dca_top1``), ``num_objects`` and the running counters (``skipped_nonfinite``;
        ``excluded_captions`` when ``mta.exclude_captions`` is set; ``dca_empty_rows`` and
        ``dca_skipped_steps`` with DCA on). Counts are floats. Every framework logs this
        same dict: the Lightning mixin under ``mta.log_prefix``, the mmengine wrapper as
        ``mta_<name>`` (names without ``loss``, so ``parse_losses`` logs them without summing).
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
        """The controller's counters (:class:`~mta_plugin.counters.MTACounters`) as one dict."""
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
    heads = [] if mta is None else [p for p in mta.parameters() if p.requires_grad]
    head_ids = {id(p) for p in heads}
    base = [p for p in (params if params is not None else model.parameters()) if p.requires_grad]
    groups: list[dict[str, Any]] = [{"params": [p for p in base if id(p) not in head_ids], **given}]
    if heads:
        assert mta is not None
        own = {k: v for k, v in (("lr", mta.config.lr), ("weight_decay", mta.config.weight_decay)) if v is not None}
        groups.append({"params": heads, **given, **own, "name": "mta"})
    return groups


class _OptimizerWatch:
    """Notices, by the second step, an optimizer that updates the model but none of the MTA heads.

    "Updated" means: held by a ``torch.optim.Optimizer`` that stepped (seen through the
    global step post-hook, which also covers fused optimizers that leave the version
    counters alone), or changed in place (the tensor's version counter moved: manual
    SGD and optimizers outside ``torch.optim``). Checked from one ``compute`` to the next.
    """

    def __init__(self, model: nn.Module, heads: list[nn.Parameter]) -> None:
        self.heads = [p for p in heads if p.requires_grad]
        head_ids = {id(p) for p in heads}
        self.others = [p for p in model.parameters() if p.requires_grad and id(p) not in head_ids]
        self.stepped: set[int] = set()
        self.versions: tuple[list[int], list[int]] | None = None
        self.done = not self.heads or not self.others
        ref = weakref.ref(self)

        def on_step(optimizer: torch.optim.Optimizer, args: Any, kwargs: Any) -> None:
            watch = ref()
            if watch is not None:
                watch.stepped.update(id(p) for g in optimizer.param_groups for p in g["params"])

        self._handle = register_optimizer_step_post_hook(on_step)

    def check(self) -> str | None:
        """The warning to give now, or None (no decision yet, or the heads are being optimized)."""
        if self.done:
            return None
        now = ([p._version for p in self.heads], [p._version for p in self.others])
        before, self.versions = self.versions, now
        stepped, self.stepped = self.stepped, set()
        if before is None:
            return None
        heads_moved = now[0] != before[0] or any(id(p) in stepped for p in self.heads)
        model_moved = now[1] != before[1] or any(id(p) in stepped for p in self.others)
        if heads_moved:
            self.done = True
            return None
        if not model_moved:
            return None  # no optimizer step since the last compute (gradient accumulation): decide later
        self.done = True
        return (
            f"The last optimizer step updated the model but none of the {len(self.heads)} MTA head parameters: "
            "the heads do not train. The optimizer was likely built before `MTA.attach` (the heads did not exist "
            "yet) or from a parameter list taken before it. HINT: build the optimizer after attach "
            "(`model.parameters()` then includes the heads, or use `mta_plugin.core.optimizer_param_groups(model, "
            "lr=...)`), or add them: `optimizer.add_param_group({'params': list(mta.parameters())})`."
        )

    def close(self) -> None:
        self._handle.remove()


def get_mta(model: nn.Module) -> MTA | None:
    """The controller attached to ``model`` (also after :meth:`MTA.detach`), or None."""
    found = getattr(model, _CONTROLLER_ATTR, None)
    return found if isinstance(found, MTA) else None


def _same_encoder(a: Any, b: Any) -> bool:
    """Two text-encoder arguments that give the same targets: the same object, equal specs, or equal identities."""
    if a is b or (isinstance(a, Mapping) and a == b):
        return True
    ident_a, ident_b = getattr(a, "identity", None), getattr(b, "identity", None)
    return ident_a is not None and ident_a == ident_b and getattr(a, "dim", None) == getattr(b, "dim", None)


def _caption_key(caption: str) -> str:
    """How ``mta.exclude_captions`` compares captions: stripped, casefolded, without a final period."""
    return caption.strip().casefold().removesuffix(".").rstrip()


def _item(x: torch.Tensor | None) -> str:
    return "n/a" if x is None else f"{x.detach().float().item():.4g}"
