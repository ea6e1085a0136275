"""The interface of an alignment objective, and what the controller hands it at each step.

An :class:`Objective` is one term ``λ·L`` of the alignment loss with everything that belongs to it: the
taps it reads, the arguments of :meth:`~mta_plugin.core.MTA.attach` it takes, the head widths it can probe, its
head (built from its config section), the step inputs it reads, its loss, its counters, its output fields and
its diagnostics. :class:`~mta_plugin.core.MTA` (the controller) builds one per enabled section at attach, in
registry order, and loops over them; it knows no objective by name.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import nn

from mta_plugin.errors import MTAError, MTAWarning, ShapeError, TapError
from mta_plugin.taps import TapSpec

if TYPE_CHECKING:
    from mta_plugin.core import MTA, AlignmentOutput


@dataclass(frozen=True)
class StepBatch:
    """The arguments of :meth:`~mta_plugin.core.MTA.compute`, checked by the controller, for every objective.

    Attributes:
        captions, text_embeddings, query_index, caption_mask: as given to ``compute`` (None where not).
        rows: the number of captioned objects M (every input and tap agrees on it).
        keep: bool ``[M]`` on the heads' device: the rows to align (``valid`` and not an excluded caption).
        inputs: the extra keyword arguments of ``compute``, each declared by an enabled objective's
            :attr:`Objective.step_inputs`.
    """

    captions: Sequence[str] | None
    text_embeddings: torch.Tensor | None
    query_index: torch.Tensor | None
    caption_mask: torch.Tensor | None
    rows: int
    keep: torch.Tensor
    inputs: Mapping[str, Any] = field(default_factory=dict)
    excluded: int = 0

    @classmethod
    def gather(
        cls,
        objectives: Sequence[Objective],
        exclude_captions: Sequence[str],
        device: torch.device,
        captions: Sequence[str] | None,
        text_embeddings: torch.Tensor | None,
        query_index: torch.Tensor | None,
        caption_mask: torch.Tensor | None,
        valid: torch.Tensor | None,
        inputs: Mapping[str, Any],
    ) -> StepBatch:
        """Check what every objective shares and build the batch: one row count M for every input and tap,
        ``valid``, the step inputs declared, and the rows whose caption is one of ``exclude_captions`` left out
        (their number is :attr:`excluded`)."""
        declared = sorted({k for o in objectives for k in o.step_inputs})
        unknown = sorted(set(inputs) - set(declared))
        if unknown:
            raise MTAError(f"Expected step inputs among those of the enabled objectives {declared}, got {unknown}")
        given = {"captions": captions, "text_embeddings": text_embeddings, "query_index": query_index,
                 "caption_mask": caption_mask}
        counts = {k: len(v) if k == "captions" else int(v.shape[0]) for k, v in given.items() if v is not None}
        for objective in objectives:
            counts.update(objective.rows())
        if len(set(counts.values())) > 1:
            got = ", ".join(f"{k}={v}" for k, v in counts.items())
            raise ShapeError(f"Expected one row per captioned object everywhere, got {got}")
        if not counts:
            raise MTAError("Expected at least one target (captions, query_index, caption_mask), got none")
        rows = next(iter(counts.values()))
        if valid is not None and (valid.shape != (rows,) or valid.dtype != torch.bool):
            raise ShapeError(
                f"Expected `valid` to be a bool tensor of shape [{rows}], got {valid.dtype} {tuple(valid.shape)}"
            )
        keep = torch.ones(rows, dtype=torch.bool, device=device) if valid is None else valid.to(device)
        excluded = 0
        if exclude_captions and captions is not None:
            skip = {caption_key(c) for c in exclude_captions}
            flags = torch.tensor([caption_key(c) in skip for c in captions], dtype=torch.bool, device=device)
            excluded = int((keep & flags).sum())
            keep = keep & ~flags
        return cls(captions, text_embeddings, query_index, caption_mask, rows, keep, dict(inputs), excluded)


@dataclass
class ObjectiveTerm:
    """One objective's result for a step.

    Attributes:
        loss: the unweighted loss ``L`` (a scalar with gradient); the controller adds ``weight · L``.
        metrics: detached diagnostics, named ``<objective>_<what>`` (``bla_cosine``), none containing ``loss``.
        outputs: this step's values of the objective's own output fields, named ``<objective>_<what>`` (DCA:
            ``dca_empty_rows``); read as ``out.outputs[name]`` or as ``out.<field>`` of the
            :class:`~mta_plugin.core.AlignmentOutput`.
    """

    loss: torch.Tensor
    metrics: dict[str, torch.Tensor] = field(default_factory=dict)
    outputs: dict[str, Any] = field(default_factory=dict)


class Objective:
    """One alignment objective. Subclass it, set the class attributes, and register it.

    Class attributes:
        name: the section (``mta.<name>``), the head's attribute (``model.mta.<name>``, so its checkpoint keys
            are ``mta.<name>.*``), the loss term's name (``train/mta/<name>``, ``loss_mta_<name>``).
        config_class: the dataclass of the section; it has ``enabled`` and ``weight`` (λ) fields.
        dimensions: head width name → the config field holding it; a field left ``None`` is read by
            :meth:`probe_dimensions` from a probe forward. Width names are shared by all objectives.
        attach_arguments: keyword arguments of :meth:`MTA.attach <mta_plugin.core.MTA.attach>` this objective
            takes in :meth:`setup` (BLA: ``text_encoder``).
        step_inputs: extra keyword arguments of :meth:`MTA.compute <mta_plugin.core.MTA.compute>` it reads
            (from ``batch.inputs``), beside the shared ``captions``, ``text_embeddings``, ``query_index``,
            ``caption_mask`` and ``valid``.
        counter_names: its running counts, named ``<name>_<what>``, kept in :attr:`counters`; they are
            saved in checkpoints with the controller's (``mta.stats``) and can be read as ``mta.stats.<counter>``.

    The controller calls, at attach: :meth:`tap_specs`, (taps resolved) :meth:`setup`, the probe with
    :meth:`probe_dimensions` if a width is missing, :meth:`build_head` (on the CPU, under the heads' own
    seeded RNG); at each step :meth:`rows` (for the common row check), :meth:`compute`, and
    :meth:`diagnostics` when a framework logs.
    """

    name: ClassVar[str]
    config_class: ClassVar[type]
    dimensions: ClassVar[Mapping[str, str]] = {}
    attach_arguments: ClassVar[tuple[str, ...]] = ()
    step_inputs: ClassVar[tuple[str, ...]] = ()
    counter_names: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: Any, mta: MTA) -> None:
        self.config = config
        self.mta = mta
        self.counters: dict[str, int] = {name: 0 for name in self.counter_names}
        self._warned_no_grad: set[str] = set()

    # ------------------------------------------------------------------ attach
    def tap_specs(self) -> dict[str, TapSpec]:
        """The taps this objective reads, by tap name (unique across objectives: prefix them with ``name``)."""
        raise NotImplementedError

    def setup(self, **arguments: Any) -> None:
        """Prepare what the head needs once the taps are resolved, from the :attr:`attach_arguments` given."""

    def differing_arguments(self, first: Mapping[str, Any], again: Mapping[str, Any]) -> list[str]:
        """Which of :attr:`attach_arguments` a second attach gave (``again``) other than the first (``first``).

        A second attach that leaves an argument out (None) keeps the first one's. Default: compared by identity.
        """
        return [k for k in self.attach_arguments if again.get(k) is not None and again[k] is not first.get(k)]

    def configured_dimensions(self) -> dict[str, int | None]:
        """The head widths as the config sets them (None: to infer)."""
        return {dim: getattr(self.config, key) for dim, key in self.dimensions.items()}

    def probe_dimensions(self) -> dict[str, int]:
        """The head widths read from this step's captures (called inside a probe forward, taps armed)."""
        return {}

    def build_head(self, dims: Mapping[str, int]) -> nn.Module:
        """The head (an ``nn.Module``, added to the model as ``<mta.attribute>.<name>``) at widths ``dims``."""
        raise NotImplementedError

    # -------------------------------------------------------------------- step
    @property
    def head(self) -> nn.Module:
        return getattr(self.mta.heads, self.name)

    @property
    def weight(self) -> float:
        return self.config.weight

    def rows(self) -> dict[str, int]:
        """Row counts of this step's captures that must equal M, by a label naming them for the error."""
        return {}

    def compute(self, batch: StepBatch) -> ObjectiveTerm:
        """Gather this objective's inputs from the captures and ``batch``, run the head, give the term."""
        raise NotImplementedError

    def diagnostics(self, out: AlignmentOutput) -> dict[str, torch.Tensor | float]:
        """Values logged after the common ones (``num_objects``, the counters), from a ``compute`` result."""
        return {}

    # ----------------------------------------------------------------- helpers
    def tapped(self, name: str) -> Any:
        """This step's capture of tap ``name``; warns once per tap if the capture cannot carry a gradient."""
        tap = self.mta.taps[name]
        value = tap.get()
        if (
            isinstance(value, torch.Tensor)
            and not value.requires_grad
            and torch.is_grad_enabled()
            and name not in self._warned_no_grad
        ):
            self._warned_no_grad.add(name)
            spec = tap.spec
            warnings.warn(
                f"Tap `{name}` on `{spec.module or '<root>'}{spec.select}` captured a tensor that does not require "
                "grad: the alignment loss trains only the MTA head behind it, not the model before it. Likely causes: "
                "reentrant activation checkpointing (`use_reentrant=True`) around that module whose inputs do not "
                "require grad (its output then has no graph), a frozen or detached upstream module. "
                "HINT: use `use_reentrant=False`, or make the checkpointed inputs require grad.",
                MTAWarning,
                stacklevel=4,
            )
        return value

    def tap_rows(self, name: str) -> dict[str, int]:
        """``{"rows of tap `<module>`": rows}`` of tap ``name``'s capture, for :meth:`rows`."""
        tap = self.mta.taps[name]
        return {f"rows of tap `{tap.spec.module}`": int(tap.get().shape[0])}


def caption_key(caption: str) -> str:
    """How ``mta.exclude_captions`` compares captions: stripped, casefolded, without a final period.

    Example:
        >>> caption_key(" The object is ignored. ") == caption_key("the object is ignored")
        True
    """
    return caption.strip().casefold().removesuffix(".").rstrip()


def last_dim(value: Any, name: str, ndim: int | None = None) -> int:
    """The width (last dimension) of a probed capture, checked to be a tensor (of ``ndim`` dimensions)."""
    if not isinstance(value, torch.Tensor):
        raise TapError(f"Expected tap `{name}` to select a tensor, got {type(value).__name__}")
    if ndim is not None and value.dim() != ndim:
        raise ShapeError(f"Expected tap `{name}` to give a {ndim}-d tensor, got shape {tuple(value.shape)}")
    return int(value.shape[-1])


def expect_rows(value: Any, rows: int, name: str, spec: TapSpec, ndim: int = 2, hint: str = "") -> None:
    """Raise :class:`ShapeError` unless ``value`` is an ``ndim``-d tensor (``hint`` is appended to the message)."""
    if not isinstance(value, torch.Tensor) or value.dim() != ndim:
        got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        raise ShapeError(
            f"Expected tap `{name}` on `{spec.module}{spec.select}` to give a {ndim}-d tensor "
            f"with {rows} rows, got {got}.{hint}"
        )
