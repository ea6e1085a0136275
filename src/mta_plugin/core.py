"""The MTA controller: taps + heads + text targets for one model, with no Lightning in sight.

:class:`MTA` validates everything (tap paths, selectors, dimensions) before it
touches the model, then registers the forward hooks and adds the heads to the
model as one submodule (``model.mta`` by default) so that whatever trains,
syncs and checkpoints the model also trains, syncs and checkpoints the heads.
:meth:`MTA.detach` removes hooks and heads, leaving exactly the bare model;
:meth:`MTA.reattach` puts the same objects back.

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
from mta_plugin.config import DCAConfig, MTAConfig
from mta_plugin.errors import MTAConfigError, MTAError, MTAWarning, NonFiniteLossError, ShapeError, TapError
from mta_plugin.heads import BLAHead, DCAHead, WeightRef, masked_mean_over_tokens
from mta_plugin.heads._precision import no_autocast
from mta_plugin.taps import TapSet, TapSpec
from mta_plugin.text_targets import TextTargets, build_text_encoder

_CONTROLLER_ATTR = "_mta_controller"


class MTAHeads(nn.Module):
    """Container of the training-only heads; the one submodule MTA adds to a model."""

    def __init__(self, bla: BLAHead | None, dca: DCAHead | None) -> None:
        super().__init__()
        self.bla = bla
        self.dca = dca


@dataclass
class AlignmentOutput:
    """Result of :meth:`MTA.compute`: the weighted loss to add, its parts and diagnostics."""

    loss: torch.Tensor
    bla: torch.Tensor | None = None
    dca: torch.Tensor | None = None
    num_objects: int = 0
    skipped: bool = False
    metrics: dict[str, torch.Tensor] = field(default_factory=dict)
    dca_empty_rows: int = 0
    dca_skipped: bool = False
    excluded_captions: int = 0
    weights: dict[str, float] = field(default_factory=dict)  # λ1, λ2 of the parts in `loss` ("bla", "dca")

    def loss_dict(self, prefix: str = "loss_mta") -> dict[str, torch.Tensor]:
        """The weighted loss terms by name, with gradient: their sum is :attr:`loss`.

        ``{f"{prefix}_bla": λ1·L_BLA, f"{prefix}_dca": λ2·L_DCA}``, a key only for a part
        that was computed. A step skipped as non-finite gives the connected zero under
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
        parts = (("bla", self.bla), ("dca", self.dca))
        return {f"{prefix}_{name}": self.weights.get(name, 1.0) * value for name, value in parts if value is not None}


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
    """Taps, heads and text targets attached to one model. Build it with :meth:`attach`."""

    def __init__(self) -> None:  # use MTA.attach
        self.model: nn.Module
        self.config: MTAConfig
        self.taps: TapSet
        self.heads: MTAHeads
        self.text: TextTargets | None = None
        self.stats = {"steps": 0, "skipped_nonfinite": 0, "empty_steps": 0}
        # What the step inputs made MTA leave out (issue 9): captioned rows with an empty caption_mask, and steps
        # whose rows were all empty (DCA skipped). Kept apart from `stats`, whose keys checkpoints already hold.
        self.input_stats = {"dca_empty_rows": 0, "dca_skipped_steps": 0, "excluded_captions": 0}
        self._warned_no_grad: set[str] = set()
        self._warned_empty_captions = False
        self._warned_shifted_mask = False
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
        specs: dict[str, TapSpec] = {}
        if cfg.bla.enabled:
            specs["bla"] = cfg.bla.tap_spec()
        if cfg.dca.enabled:
            specs.update(cfg.dca.tap_specs())
        compiled = _compiled_on_tap_paths(model, [s.module for s in specs.values()])
        if compiled is not None:
            raise MTAError(
                f"Expected MTA to attach before `torch.compile`, but {compiled} is already compiled: forward hooks "
                "added after the first compiled call are silently ignored, so the heads would never see a feature. "
                "HINT: attach first (the MTA callback attaches in `setup`), then compile; or attach to the "
                "uncompiled module (`compiled._orig_mod`)."
            )
        self.taps = TapSet(model, specs)  # resolves every path; raises before any hook exists
        if cfg.bla.enabled:
            with preserved_rng():  # a text encoder may initialise modules before loading weights
                encoder = build_text_encoder(text_encoder if text_encoder is not None else cfg.text_encoder)
            self.text = TextTargets(encoder, cfg.text_cache_dir)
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
        cfg = self.config
        dims = {
            "bla_in": cfg.bla.in_dim,
            "num_classes": cfg.dca.num_classes,
            "box_dim": cfg.dca.box_dim,
            "caption_dim": cfg.dca.caption_dim,
        }
        needed = {k for k, v in dims.items() if v is None}
        if not cfg.bla.enabled:
            needed.discard("bla_in")
        if not cfg.dca.enabled:
            needed -= {"num_classes", "box_dim", "caption_dim"}
        if needed:
            if probe is None:
                raise MTAConfigError(
                    f"Cannot infer head dimensions {sorted(needed)}: set them in the config "
                    "(`mta.bla.in_dim`, `mta.dca.num_classes`, `mta.dca.box_dim`, `mta.dca.caption_dim`) "
                    "or give a probe (a LightningModule method `mta_probe_forward` or `example_input_array`)"
                )
            dims.update({k: v for k, v in self._probe(probe).items() if k in needed})
        return {k: int(v) for k, v in dims.items() if v is not None}

    def _probe(self, probe: Callable[[], Any]) -> dict[str, int]:
        """Run ``probe`` once with the hooks on and read the widths; RNG streams and buffers are restored after."""
        self.taps.attach()
        try:
            with preserved_rng(), preserved_buffers(self.model), self.taps.step(), torch.enable_grad():
                probe()
                got = {}
                if "bla" in self.taps.taps:
                    got["bla_in"] = _last_dim(self.taps["bla"].get(), "bla", 2)
                if "dca_cls" in self.taps.taps:
                    got["num_classes"] = _last_dim(self.taps["dca_cls"].get(), "dca.cls_tap")
                    got["box_dim"] = _last_dim(self.taps["dca_box"].get(), "dca.box_tap")
                    got["caption_dim"] = _last_dim(self.taps["dca_caption"].get(), "dca.caption_tap", 3)
        finally:
            self.taps.detach()
        return got

    def _build_heads(self, dims: dict[str, int]) -> MTAHeads:
        cfg = self.config
        bla = dca = None
        if cfg.bla.enabled:
            assert self.text is not None
            b = cfg.bla
            bla = BLAHead(dims["bla_in"], self.text.dim, b.hidden_dim, b.num_layers, b.objective, b.temperature_init,
                          input_norm=b.input_norm, init=b.init)
        if cfg.dca.enabled:
            d = cfg.dca
            w_out = _resolve_output_embedding(self.model, d, dims["caption_dim"])
            dca = DCAHead(
                num_classes=dims["num_classes"],
                box_dim=dims["box_dim"],
                caption_dim=dims["caption_dim"],
                dim=d.dim,
                num_prompts=d.num_prompts,
                hidden_dim=d.hidden_dim,
                num_layers=d.num_layers,
                objective=d.objective,
                temperature_init=d.temperature_init,
                max_logit_scale=d.max_logit_scale,
                gather_distributed=d.gather_distributed,
                cls_activation=d.cls_activation,
                caption_hidden_dim=d.caption_hidden_dim,
                caption_rank=d.caption_rank,
                caption_norm=d.caption_norm,
                caption_projection="low_rank" if w_out is None else "output_embedding",
                output_embedding=w_out,
            )
        heads = MTAHeads(bla, dca)  # built on the CPU (see seeded_cpu_rng), then moved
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
            metrics={k: detach(v) for k, v in out.metrics.items()},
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
        """Build ``λ1·L_BLA + λ2·L_DCA`` from this step's captures and targets.

        Args:
            captions: the GT caption of each captioned object (row order of the
                caption head's batch). Not needed when ``text_embeddings`` is given.
            text_embeddings: ``[M, text_dim]`` precomputed targets, instead of captions.
            query_index: which detection query each captioned object is: ``[M, 2]``
                (batch, query) for ``[B, Q, C]`` outputs, or ``[M]`` for ``[N, C]``.
            caption_mask: ``[M, T]`` True at the logits positions of each caption's tokens.
            valid: optional ``[M]`` bool, False for padded/repeated rows to leave out.
        """
        cfg = self.config
        self.stats["steps"] += 1
        self._watch_optimizer()
        metrics: dict[str, torch.Tensor] = {}
        parts: dict[str, torch.Tensor] = {}
        rows = self._rows(captions, text_embeddings, query_index, caption_mask)
        keep = self._keep_mask(valid, rows)
        keep, excluded = self._exclude_captions(keep, captions)
        if cfg.bla.enabled:
            tokens = self._tapped("bla")
            _expect_rows(tokens, rows, "bla", self.taps["bla"].spec)
            if text_embeddings is None:
                if captions is None:
                    raise MTAError("Expected `captions` or `text_embeddings` for BLA, got neither")
                assert self.text is not None
                text_embeddings = self.text(list(captions))
            target = text_embeddings.to(tokens.device)
            out = self.heads.bla(tokens[keep], target[keep])
            parts["bla"], metrics["bla_cosine"] = out.loss, out.cosine
        empty_rows, dca_skipped = 0, False
        if cfg.dca.enabled:
            cls_rows, box_rows = self._detection_rows(query_index, rows)
            logits = self._tapped("dca_caption")
            _expect_rows(logits, rows, "dca_caption", self.taps["dca_caption"].spec, ndim=3)
            mask = _checked_caption_mask(caption_mask, logits).to(logits.device)
            self._warn_if_shifted(mask)
            dca_keep, empty_rows, dca_skipped = self._dca_rows(keep, mask)
            with no_autocast(logits.device):  # the reduction keeps the logits' own dtype (no autocast downcast)
                features = masked_mean_over_tokens(logits, mask)
            out = self.heads.dca(cls_rows[dca_keep], box_rows[dca_keep], features[dca_keep])
            parts["dca"], metrics["dca_top1"] = out.loss, out.top1
            metrics["dca_attention_entropy"] = out.attention_entropy  # caption side; 0 = collapsed (DESIGN §7)
        num = int(keep.sum()) if keep.dtype == torch.bool else rows
        if num == 0:
            self.stats["empty_steps"] += 1
        total = sum(getattr(cfg, k).weight * v for k, v in parts.items())
        result = AlignmentOutput(total, parts.get("bla"), parts.get("dca"), num, False, metrics, empty_rows,
                                 dca_skipped, excluded, weights={k: getattr(cfg, k).weight for k in parts})
        self.last_output = self._check_finite(result)
        return self.last_output

    def _exclude_captions(self, keep: torch.Tensor, captions: Sequence[str] | None) -> tuple[torch.Tensor, int]:
        """Leave out the rows whose caption is one of ``mta.exclude_captions`` (not a description); count them."""
        if not self.config.exclude_captions or captions is None:
            return keep, 0
        excluded = {_caption_key(c) for c in self.config.exclude_captions}
        flags = torch.tensor([_caption_key(c) in excluded for c in captions], dtype=torch.bool, device=keep.device)
        count = int((keep & flags).sum())
        self.input_stats["excluded_captions"] += count
        return keep & ~flags, count

    def _dca_rows(self, keep: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, int, bool]:
        """Leave rows whose caption mask is empty out of DCA (their feature would be a zero vector); count them.

        Returns the rows DCA uses, how many kept rows had an empty mask, and whether
        DCA is skipped this step because every kept row was empty (its loss is then a
        connected zero, so DDP still sees every head parameter used).
        """
        nonempty = mask.any(dim=1).to(keep.device)
        empty = int((keep & ~nonempty).sum())
        dca_keep = keep & nonempty
        skipped = bool(keep.any()) and not bool(dca_keep.any())
        self.input_stats["dca_empty_rows"] += empty
        self.input_stats["dca_skipped_steps"] += int(skipped)
        if empty and not self._warned_empty_captions:
            self._warned_empty_captions = True
            warnings.warn(
                f"{empty} captioned object(s) of this step have an all-False `caption_mask` row: they are left out "
                "of DCA (a masked mean over no token is a zero vector) and counted in `input_stats['dca_empty_rows']` "
                f"(logged as `{self.config.log_prefix}/dca_empty_rows`); a step where every row is empty skips DCA "
                "(`dca_skipped_steps`). HINT: mark padded rows with `valid=False`; check that the mask is True at "
                "the logits positions of each caption's tokens.",
                MTAWarning,
                stacklevel=3,
            )
        return dca_keep, empty, skipped

    def _warn_if_shifted(self, mask: torch.Tensor) -> None:
        """Warn once when the mask covers the last logits position of every row: the usual off-by-one.

        The last position of a causal LM's logits predicts the token after the sequence, which no caption
        has; a mask True there in every row most likely marks the positions *of* the caption tokens
        (``labels != -100``) instead of the positions that predict them (see :mod:`mta_plugin.step_inputs`).
        """
        if self._warned_shifted_mask or not self.config.dca.check_caption_mask:
            return
        if mask.dim() == 2 and mask.shape[0] > 0 and mask.shape[1] > 1 and bool(mask[:, -1].all()):
            self._warned_shifted_mask = True
            warnings.warn(
                "`caption_mask` is True at the last logits position of every row: that position predicts the token "
                "after the sequence, so the mask likely marks the positions *of* the caption tokens (e.g. "
                "`labels != -100`) rather than the positions whose logits predict them, one step too far right. "
                "HINT: `mta_plugin.caption_mask_from_labels(labels)` for Hugging Face labels; if your logits are "
                "already aligned to their targets, set `mta.dca.check_caption_mask: false`.",
                MTAWarning,
                stacklevel=4,
            )

    def _tapped(self, name: str) -> Any:
        """This step's capture of tap ``name``; warns once per tap if the capture cannot carry a gradient."""
        value = self.taps[name].get()
        if (
            isinstance(value, torch.Tensor)
            and not value.requires_grad
            and torch.is_grad_enabled()
            and name not in self._warned_no_grad
        ):
            self._warned_no_grad.add(name)
            spec = self.taps[name].spec
            warnings.warn(
                f"Tap `{name}` on `{spec.module or '<root>'}{spec.select}` captured a tensor that does not require "
                "grad: the alignment loss trains only the MTA head behind it, not the model before it. Likely causes: "
                "reentrant activation checkpointing (`use_reentrant=True`) around that module whose inputs do not "
                "require grad (its output then has no graph), a frozen or detached upstream module. "
                "HINT: use `use_reentrant=False`, or make the checkpointed inputs require grad.",
                MTAWarning,
                stacklevel=3,
            )
        return value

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
        if "bla" in self.taps.taps:
            counts[f"rows of tap `{self.taps['bla'].spec.module}`"] = int(self.taps["bla"].get().shape[0])
        if "dca_caption" in self.taps.taps:
            counts[f"rows of tap `{self.taps['dca_caption'].spec.module}`"] = int(
                self.taps["dca_caption"].get().shape[0]
            )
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

    def _detection_rows(self, query_index: torch.Tensor | None, rows: int) -> tuple[torch.Tensor, torch.Tensor]:
        if query_index is None:
            raise MTAError("Expected `query_index` (which detection query each captioned object is) for DCA")
        out = []
        for name in ("dca_cls", "dca_box"):
            value = self._tapped(name)
            spec = self.taps[name].spec
            if not isinstance(value, torch.Tensor):
                raise TapError(
                    f"Expected tap `{name}` on `{spec.module}{spec.select}` to select a tensor, "
                    f"got {type(value).__name__}"
                )
            qi = query_index.to(value.device).long()
            if value.dim() == 3 and qi.dim() == 2 and qi.shape[-1] == 2:
                _check_index(qi[:, 0], value.shape[0], "query_index[:, 0] (batch)")
                _check_index(qi[:, 1], value.shape[1], "query_index[:, 1] (query)")
                out.append(value[qi[:, 0], qi[:, 1]])
            elif value.dim() == 2 and qi.dim() == 1:
                _check_index(qi, value.shape[0], "query_index")
                out.append(value[qi])
            else:
                raise ShapeError(
                    f"Expected tap `{name}` ({spec.module}{spec.select}) to give [B, Q, C] with query_index [M, 2], "
                    f"or [N, C] with query_index [M]; got {tuple(value.shape)} and {tuple(query_index.shape)}"
                )
        return out[0], out[1]

    def _check_finite(self, result: AlignmentOutput) -> AlignmentOutput:
        if bool(torch.isfinite(result.loss.detach())):
            return result
        if self.config.on_nonfinite == "raise":
            raise NonFiniteLossError(
                f"Non-finite alignment loss (bla={_item(result.bla)}, dca={_item(result.dca)}). "
                "HINT: set `mta.on_nonfinite: skip` to skip such steps (they are counted and logged)."
            )
        self.stats["skipped_nonfinite"] += 1
        zero = sum(p.sum() for p in self.heads.parameters()) * 0.0
        excluded = result.excluded_captions
        return AlignmentOutput(zero, None, None, result.num_objects, True, {}, excluded_captions=excluded)

    def diagnostics(self, out: AlignmentOutput) -> dict[str, torch.Tensor | float]:
        """What to log beside the loss for one :meth:`compute` result: detached, no name contains ``loss``.

        The unweighted parts (``bla``, ``dca``), the heads' metrics (``bla_cosine``,
        ``dca_top1``), ``num_objects`` and the running counters (``skipped_nonfinite``;
        ``excluded_captions`` when ``mta.exclude_captions`` is set; ``dca_empty_rows`` and
        ``dca_skipped_steps`` with DCA on). Counts are floats. Every framework logs this
        same dict: the Lightning mixin under ``mta.log_prefix``, the mmengine wrapper as
        ``mta_<name>`` (names without ``loss``, so ``parse_losses`` logs them without summing).
        """
        values: dict[str, torch.Tensor | float] = {}
        if out.bla is not None:
            values["bla"] = out.bla.detach()
        if out.dca is not None:
            values["dca"] = out.dca.detach()
        values.update({key: value.detach() for key, value in out.metrics.items()})
        values["num_objects"] = float(out.num_objects)
        values["skipped_nonfinite"] = float(self.stats["skipped_nonfinite"])
        if self.config.exclude_captions:
            values["excluded_captions"] = float(out.excluded_captions)
        if self.config.dca.enabled:
            values["dca_empty_rows"] = float(out.dca_empty_rows)
            values["dca_skipped_steps"] = float(self.input_stats["dca_skipped_steps"])
        return values

    def state_dict(self) -> dict[str, int]:
        """The controller's counters: ``stats`` (steps, empty, non-finite) and ``input_stats`` (empty caption rows)."""
        return {**self.stats, **self.input_stats}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Restore counters saved by :meth:`state_dict` (older checkpoints without ``input_stats`` keys load too)."""
        for counters in (self.stats, self.input_stats):
            counters.update({k: int(v) for k, v in state.items() if k in counters})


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


def _resolve_output_embedding(model: nn.Module, dca: DCAConfig, caption_dim: int) -> WeightRef | None:
    """The LM output embedding ``W_out [V, H]`` that DCA's Φ^cap projects through, or None for ``low_rank``.

    ``mta.dca.output_embedding`` (a dotted parameter path relative to ``model``) wins; else, for ``auto`` and
    ``output_embedding``, the caption tap's module, then its ancestors (nearest first), then its descendants are
    asked for ``get_output_embeddings()`` (Hugging Face LMs; PEFT wrappers forward it) returning a module of
    ``model`` whose ``.weight`` is ``[caption_dim, H]``. Nothing is changed on the model. ``auto`` without a
    match falls back to ``low_rank`` with one :class:`MTAWarning`; ``output_embedding`` raises.

    Raises:
        MTAConfigError: a configured path that names no ``[caption_dim, H]`` tensor of ``model``, or
            ``caption_projection: output_embedding`` with nothing found.
    """
    mode = dca.caption_projection
    if mode == "low_rank":
        return None
    key = "mta.dca.output_embedding"
    if dca.output_embedding is not None:
        path = dca.output_embedding.strip(".")
        owner_path, _, name = path.rpartition(".")
        try:
            owner = model.get_submodule(owner_path)
        except AttributeError as err:
            raise MTAConfigError(
                f"Expected `{key}` to be a parameter path of `{type(model).__name__}`, but `{path}` does not "
                f"resolve ({err}). HINT: run `mta-inspect` or list `model.named_parameters()`."
            ) from None
        value = getattr(owner, name, None)
        if not isinstance(value, torch.Tensor) or value.dim() != 2 or value.shape[0] != caption_dim:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise MTAConfigError(
                f"Expected `{key}` = `{path}` to be the LM's output embedding [V, H] with V = {caption_dim} "
                f"(the caption logits' width), got {got}"
            )
        return WeightRef(owner, name, path)
    names = {id(m): n for n, m in model.named_modules()}
    tap = dca.tap_specs()["dca_caption"].module
    parts = tap.split(".") if tap else []
    try:
        start = model.get_submodule(tap)
        ancestors = [model.get_submodule(".".join(parts[:i])) for i in range(len(parts) - 1, -1, -1)]
        candidates = [start, *ancestors, *(m for _, m in start.named_modules() if m is not start)]
    except AttributeError:  # a tap path TapSet resolves some other way: nothing to search from
        candidates = []
    seen, mismatched = set(), []
    for candidate in candidates:
        get = getattr(candidate, "get_output_embeddings", None)
        if id(candidate) in seen or not callable(get):
            continue
        seen.add(id(candidate))
        try:
            emb = get()
        except (NotImplementedError, AttributeError):
            continue
        weight = getattr(emb, "weight", None) if isinstance(emb, nn.Module) else None
        if not isinstance(weight, torch.Tensor) or weight.dim() != 2 or id(emb) not in names:
            continue
        path = f"{names[id(emb)]}.weight"
        if weight.shape[0] != caption_dim:
            mismatched.append(f"`{path}` {tuple(weight.shape)}")
            continue
        return WeightRef(emb, "weight", path)
    found = f"; found only {', '.join(mismatched)}, not V = {caption_dim}" if mismatched else ""
    if mode == "output_embedding":
        raise MTAConfigError(
            f"Expected `{key}` (the LM's output embedding [V, H], V = {caption_dim}) for "
            f"`mta.dca.caption_projection: output_embedding`, but none was set and `get_output_embeddings()` on "
            f"`{tap or '<root>'}`, its ancestors and descendants gave none{found}. HINT: set `{key}` to its "
            "parameter path, e.g. `caption_head.llm.lm_head.weight`."
        )
    warnings.warn(
        f"DCA found no LM output embedding near the caption tap `{tap or '<root>'}`{found}: Φ^cap falls back to "
        f"`low_rank` (a V-wide trainable layer, which stays at chance at V >= 32,000 on "
        f"benchmarks/bench_dca_caption_projection.py). HINT: set `{key}` to the LM's output embedding "
        "parameter path (e.g. `caption_head.llm.lm_head.weight`), or `mta.dca.caption_projection: low_rank` "
        "to silence this.",
        MTAWarning,
        stacklevel=4,
    )
    return None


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


def _last_dim(value: Any, name: str, ndim: int | None = None) -> int:
    if not isinstance(value, torch.Tensor):
        raise TapError(f"Expected tap `{name}` to select a tensor, got {type(value).__name__}")
    if ndim is not None and value.dim() != ndim:
        raise ShapeError(f"Expected tap `{name}` to give a {ndim}-d tensor, got shape {tuple(value.shape)}")
    return int(value.shape[-1])


def _expect_rows(value: Any, rows: int, name: str, spec: TapSpec, ndim: int = 2) -> None:
    if not isinstance(value, torch.Tensor) or value.dim() != ndim:
        got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        hint = (
            " HINT: select the object token, e.g. `[:, 0]`."
            if name == "bla" and getattr(value, "dim", lambda: 0)() == 3
            else ""
        )
        raise ShapeError(
            f"Expected tap `{name}` on `{spec.module}{spec.select}` to give a {ndim}-d tensor "
            f"with {rows} rows, got {got}.{hint}"
        )


def _checked_caption_mask(mask: Any, logits: torch.Tensor) -> torch.Tensor:
    """``caption_mask`` as given, after checking it is a bool ``[M, T]`` tensor matching the caption logits."""
    if mask is None:
        raise MTAError("Expected `caption_mask` [M, T] for DCA, got None")
    if not isinstance(mask, torch.Tensor):
        raise MTAError(f"Expected `caption_mask` to be a bool tensor [M, T], got {type(mask).__name__}")
    if mask.dtype != torch.bool:
        values = f" with values in [{int(mask.min())}, {int(mask.max())}]" if mask.numel() else ""
        raise MTAError(
            f"Expected `caption_mask` to be a bool tensor (True at the logits positions of each caption's tokens), "
            f"got {mask.dtype}{values}. Integer token ids or a float weighting would be averaged as weights, "
            "silently. HINT: pass a bool mask, e.g. `labels != pad_id` or `attention_mask.bool()`, aligned with "
            "the logits' positions."
        )
    expected = tuple(logits.shape[:2])
    if tuple(mask.shape) != expected:
        raise ShapeError(
            f"Expected `caption_mask` to have shape {list(expected)} (rows, positions of the caption logits), "
            f"got {list(mask.shape)}"
        )
    return mask


def _check_index(index: torch.Tensor, size: int, name: str) -> None:
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= size):
        raise ShapeError(f"Expected `{name}` in [0, {size}), got values in [{int(index.min())}, {int(index.max())}]")
