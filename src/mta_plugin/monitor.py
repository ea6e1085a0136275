"""Gradient monitor: how large the task, BLA and DCA gradients are on each part of the model, and how aligned.

On a monitored step, :meth:`GradientMonitor.before_backward` (the graph is intact) takes the gradient of each
weighted MTA term (``λ1·L_BLA``, ``λ2·L_DCA``) with respect to the model's own trainable parameters (the MTA
heads left out) through ``torch.autograd.grad(..., retain_graph=True, allow_unused=True)``, which does not touch
``.grad``: training stays bitwise the same. After the main backward, :meth:`GradientMonitor.after_backward`
reads ``.grad`` (the total) and takes the task gradient (the user's det + LM loss) as total − Σ MTA terms. Per
parameter group it reports the norms of the task and of each term's gradient, the cosine between the summed
MTA gradient and the task gradient, the ratio of their norms, Adam's mean √v (``exp_avg_sq``) when the
optimizer has it, and, over all trainable parameters and over the model without the heads, the gradient norm
before clipping. No Lightning here; :class:`~mta_plugin.lightning.MTACallback` calls it from
``on_before_backward`` / ``on_before_optimizer_step`` when ``mta.monitor.every_n_steps > 0``.

A hand-written loop (mmcv / mmengine style, no Lightning)::

    monitor = GradientMonitor.from_controller(mta, every_n_steps=10)
    for step, batch in enumerate(loader):
        with mta.step():
            task, out = my_losses(model, batch), mta.compute(**targets(batch))
            monitor.before_backward(step, out)           # autograd.grad of λ1·L_BLA and λ2·L_DCA
            (task + out.loss).backward()
        record = monitor.after_backward(step, optimizer)  # before clipping; None off the monitored steps
        optimizer.step(); optimizer.zero_grad()

Cost on a monitored step: one extra (partial) backward per MTA term and one gradient copy per term of the
parameters it reaches. Single process only: under DDP ``.grad`` is averaged across ranks, the terms are not.
"""

from __future__ import annotations

import csv
import difflib
import math
import re
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from mta_plugin.errors import MTAConfigError, MTAError

if TYPE_CHECKING:
    from mta_plugin.core import MTA, AlignmentOutput

STATS = ("grad_task", "grad_bla", "grad_dca", "cos_mta_task", "ratio_mta_task", "adam_sqrt_v")
"""The per-group stats with BLA and DCA on (``grad_<name>``: one per objective)."""
TOTALS = ("grad_total_preclip", "grad_stack_preclip")
MODEL_GROUP = "model"  # every trainable parameter of the model, the MTA heads left out


def group_key(name: str) -> str:
    """A logger-safe group name: module paths keep their dots, anything but ``[A-Za-z0-9_.-]`` becomes ``_``.

    Example:
        >>> group_key("stack.caption_head.visual_blocks.0"), group_key(""), group_key("a b|c")
        ('stack.caption_head.visual_blocks.0', 'root', 'a_b_c')
    """
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", name) or "root"


def weighted_terms(output: AlignmentOutput | None, controller: MTA) -> dict[str, torch.Tensor | None]:
    """The MTA terms actually added to the loss: ``{"bla": λ1·L_BLA, "dca": λ2·L_DCA}`` (None where absent).

    One key per enabled objective of ``controller``, in its order.
    """
    terms: dict[str, torch.Tensor | None] = {}
    for objective in controller.objectives:
        part = None if output is None or output.skipped else output.terms.get(objective.name)
        terms[objective.name] = None if part is None else objective.weight * part
    return terms


class GradientMonitor:
    """Per-group norms and cosine of the task and MTA gradients, on every ``every_n_steps``-th step.

    Args:
        model: the model (heads attached or not); its trainable parameters are monitored.
        controller: the attached :class:`~mta_plugin.core.MTA` (its heads are left out of the groups, its taps
            name the default groups, its config weights an :class:`~mta_plugin.core.AlignmentOutput`).
        every_n_steps: monitor the steps ``step % every_n_steps == 0``; 0 never monitors.
        groups: module paths (or parameter names) to report; None: the tapped modules and the parameter-name
            prefixes of ``depth`` components that an MTA term's gradient reaches, fixed at the first
            monitored step. The group ``model`` (every non-head trainable parameter) is always reported.
        depth: the prefix length of the default groups (2: ``stack.caption_head``, ``stack.img_backbone``).
        max_history: how many monitored steps :attr:`history` keeps (oldest dropped first).

    Attributes:
        history: one dict per monitored step: ``step``, ``grad_total_preclip``, ``grad_stack_preclip`` and
            ``<group>/<stat>`` for the stats of :data:`STATS` (``cos_mta_task`` and ``ratio_mta_task`` are NaN
            where a gradient is zero; ``adam_sqrt_v`` only once the optimizer has state).
    """

    def __init__(
        self,
        model: nn.Module,
        controller: MTA | None = None,
        every_n_steps: int = 1,
        groups: Sequence[str] | None = None,
        depth: int = 2,
        max_history: int = 10_000,
    ) -> None:
        if not isinstance(every_n_steps, int) or every_n_steps < 0:
            raise MTAConfigError(f"Expected `every_n_steps` to be an int >= 0, got {every_n_steps!r}")
        if not isinstance(depth, int) or depth < 1:
            raise MTAConfigError(f"Expected `depth` to be an int >= 1, got {depth!r}")
        self.model = model
        self.controller = controller
        self.every_n_steps = every_n_steps
        self.user_groups = None if groups is None else [str(g) for g in groups]
        self.depth = depth
        self.history: deque[dict[str, float]] = deque(maxlen=max_history)
        self.groups: dict[str, list[str]] | None = None  # group -> parameter names, fixed at the first record
        self._step: int | None = None
        self._names: list[str] = []
        self._term_grads: dict[str, list[torch.Tensor | None]] = {}

    @classmethod
    def from_controller(cls, controller: MTA, **overrides: Any) -> GradientMonitor:
        """A monitor of ``controller.model`` with the settings of ``controller.config.monitor`` (or ``overrides``)."""
        cfg = controller.config.monitor
        kwargs: dict[str, Any] = {"every_n_steps": cfg.every_n_steps, "groups": cfg.groups, "depth": cfg.depth,
                                  "max_history": cfg.max_history}
        kwargs.update(overrides)
        return cls(controller.model, controller, **kwargs)

    # ------------------------------------------------------------------ steps
    def should_run(self, step: int) -> bool:
        """Whether ``step`` (the optimizer-step count, 0-based) is monitored."""
        return self.every_n_steps > 0 and step % self.every_n_steps == 0

    def before_backward(
        self,
        step: int,
        terms: AlignmentOutput | Mapping[str, torch.Tensor | None] | None = None,
        scale: float = 1.0,
    ) -> bool:
        """Take each MTA term's gradient now, while the graph is intact (call it before ``loss.backward()``).

        Several calls for one ``step`` (gradient accumulation) add up, as ``.grad`` does.

        Args:
            step: the optimizer-step count; nothing happens unless :meth:`should_run`.
            terms: the weighted terms (``{"bla": λ1·L_BLA, "dca": λ2·L_DCA}``), or the step's
                :class:`~mta_plugin.core.AlignmentOutput` (weighted with the controller's config), or None
                for the controller's ``last_output``.
            scale: the factor the loss is multiplied by before backward (Lightning: 1 / accumulate_grad_batches).

        Returns:
            Whether the step is monitored.
        """
        if not self.should_run(step):
            return False
        named = self._named_parameters()
        names = [n for n, _ in named]
        if self._step != step or names != self._names:
            self._step, self._names, self._term_grads = step, names, {}
        params = [p for _, p in named]
        for name, term in self._terms(terms).items():
            grads: Sequence[torch.Tensor | None] = [None] * len(params)
            if term is not None and term.requires_grad and params:
                try:
                    grads = torch.autograd.grad(term, params, grad_outputs=torch.full_like(term, scale),
                                                retain_graph=True, allow_unused=True)
                except RuntimeError as err:
                    raise MTAError(
                        f"The gradient monitor could not differentiate the `{name}` term ({err}). HINT: reentrant "
                        "activation checkpointing (`use_reentrant=True`) does not support torch.autograd.grad; use "
                        "`use_reentrant=False` or switch the monitor off (`mta.monitor.every_n_steps=0`)."
                    ) from err
            kept = self._term_grads.setdefault(name, [None] * len(params))
            for i, g in enumerate(grads):
                if g is not None:
                    kept[i] = g.detach() if kept[i] is None else kept[i] + g.detach()
        return True

    def after_backward(
        self, step: int, optimizer: torch.optim.Optimizer | Iterable[torch.optim.Optimizer] | None = None
    ) -> dict[str, float] | None:
        """Read ``.grad`` (after backward, before clipping), compute the record, append it to :attr:`history`.

        Args:
            step: the step given to :meth:`before_backward`.
            optimizer: the optimizer(s), for Adam's ``exp_avg_sq`` (optional).

        Returns:
            The record (see :attr:`history`), or None when ``step`` was not monitored.
        """
        if self._step != step or not self.should_run(step):
            return None
        named = self._named_parameters()
        if [n for n, _ in named] != self._names:
            raise MTAError("The model's trainable parameters changed between before_backward and after_backward")
        record = self._record(step, named, optimizer)
        self._step, self._term_grads = None, {}
        self.history.append(record)
        return record

    def reset(self) -> None:
        """Forget the pending step, the fixed groups and the history."""
        self._step, self._term_grads, self.groups = None, {}, None
        self.history.clear()

    # -------------------------------------------------------------- internals
    def _terms(
        self, terms: AlignmentOutput | Mapping[str, torch.Tensor | None] | None
    ) -> dict[str, torch.Tensor | None]:
        if isinstance(terms, Mapping):
            return dict(terms)
        if self.controller is None:
            raise MTAError("Expected the weighted MTA terms as a mapping {'bla': ..., 'dca': ...} (no controller)")
        if terms is None:
            terms = self.controller.last_output
        return weighted_terms(terms, self.controller)

    def _head_ids(self) -> set[int]:
        if self.controller is None:
            return set()
        return {id(p) for p in self.controller.heads.parameters()}

    def _named_parameters(self) -> list[tuple[str, nn.Parameter]]:
        heads = self._head_ids()
        return [(n, p) for n, p in self.model.named_parameters() if p.requires_grad and id(p) not in heads]

    def _resolve_groups(self, names: list[str], reached: set[str]) -> dict[str, list[str]]:
        groups: dict[str, list[str]] = {MODEL_GROUP: list(names)}
        if self.user_groups is not None:
            for path in self.user_groups:
                members = _members(names, path)
                if not members:
                    close = difflib.get_close_matches(path, _prefixes(names), n=1)
                    hint = f"did you mean `{close[0]}`?" if close else "run `mta-inspect` to list module paths"
                    raise MTAConfigError(
                        f"Expected `mta.monitor.groups` entry `{path}` to name a module with trainable parameters "
                        f"(the MTA heads excluded), found none. HINT: {hint}"
                    )
                groups.setdefault(group_key(path), members)
            return groups
        paths: list[str] = []
        if self.controller is not None:
            paths += [tap.spec.module for tap in self.controller.taps]
        paths += [".".join(n.split(".")[: self.depth]) for n in names if n in reached]
        for path in dict.fromkeys(paths):
            members = _members(names, path)
            if members:
                groups.setdefault(group_key(path), members)
        return groups

    @torch.no_grad()
    def _record(
        self, step: int, named: list[tuple[str, nn.Parameter]], optimizer: Any
    ) -> dict[str, float]:
        names = self._names
        terms = list(self._term_grads)
        if self.groups is None:
            reached = {names[i] for grads in self._term_grads.values() for i, g in enumerate(grads) if g is not None}
            self.groups = self._resolve_groups(names, reached)
        states = _optimizer_states(optimizer)
        rows: dict[str, list[torch.Tensor]] = {k: [] for k in ("task", "mta", "dot", "total", "v_sum", "v_n")}
        rows.update({f"term_{t}": [] for t in terms})
        zero = None
        for i, (_, p) in enumerate(named):
            zero = torch.zeros((), dtype=torch.float64, device=p.device) if zero is None else zero
            total = None if p.grad is None else p.grad.detach().float()
            mta = None
            for t in terms:
                g = self._term_grads[t][i]
                rows[f"term_{t}"].append(zero if g is None else _sq(g))
                if g is not None:
                    mta = g.float() if mta is None else mta + g.float()
            task = total if mta is None else (-mta if total is None else total - mta)
            rows["task"].append(zero if task is None else _sq(task))
            rows["mta"].append(zero if mta is None else _sq(mta))
            rows["dot"].append(zero if mta is None or task is None else (mta * task).sum().double())
            rows["total"].append(zero if total is None else _sq(total))
            v = states.get(id(p), {}).get("exp_avg_sq")
            has_v = isinstance(v, torch.Tensor) and v.shape == p.shape
            rows["v_sum"].append(v.float().sqrt().sum().double() if has_v else zero)
            rows["v_n"].append(zero + (p.numel() if has_v else 0))
        index = {n: i for i, n in enumerate(names)}
        table = {k: (torch.stack(v).cpu().tolist() if v else []) for k, v in rows.items()}
        record: dict[str, float] = {"step": float(step)}
        heads_sq = sum(
            float(_sq(p.grad.detach().float()))
            for p in (self.controller.heads.parameters() if self.controller is not None else ())
            if p.requires_grad and p.grad is not None
        )
        stack_sq = sum(table["total"])
        record["grad_total_preclip"] = math.sqrt(stack_sq + heads_sq)
        record["grad_stack_preclip"] = math.sqrt(stack_sq)
        for group, members in self.groups.items():
            idx = [index[n] for n in members if n in index]

            def total_of(key: str, idx: list[int] = idx) -> float:
                return sum(table[key][i] for i in idx)

            task, mta, dot = total_of("task"), total_of("mta"), total_of("dot")
            record[f"{group}/grad_task"] = math.sqrt(task)
            for t in terms:
                record[f"{group}/grad_{t}"] = math.sqrt(total_of(f"term_{t}"))
            denom = math.sqrt(task) * math.sqrt(mta)
            record[f"{group}/cos_mta_task"] = max(-1.0, min(1.0, dot / denom)) if denom > 0 else math.nan
            record[f"{group}/ratio_mta_task"] = math.sqrt(mta) / math.sqrt(task) if task > 0 else math.nan
            v_n = total_of("v_n")
            if v_n > 0:
                record[f"{group}/adam_sqrt_v"] = total_of("v_sum") / v_n
        return record


def _sq(g: torch.Tensor) -> torch.Tensor:
    return g.float().pow(2).sum().double()


def _members(names: Sequence[str], path: str) -> list[str]:
    if path == "":
        return list(names)
    return [n for n in names if n == path or n.startswith(path + ".")]


def _prefixes(names: Iterable[str]) -> list[str]:
    found: dict[str, None] = {}
    for n in names:
        parts = n.split(".")
        for k in range(1, len(parts) + 1):
            found[".".join(parts[:k])] = None
    return list(found)


def _optimizer_states(optimizer: Any) -> dict[int, Mapping[str, Any]]:
    if optimizer is None:
        return {}
    optimizers = [optimizer] if hasattr(optimizer, "state") else list(optimizer)
    states: dict[int, Mapping[str, Any]] = {}
    for opt in optimizers:
        for p, s in getattr(opt, "state", {}).items():
            states[id(p)] = s
    return states


def find_metrics_csv(path: str | Path) -> Path:
    """The CSV logger's ``metrics.csv`` for ``path``: the file itself, or the newest one under a run folder."""
    path = Path(path)
    if path.is_file():
        return path
    found = sorted(path.rglob("metrics.csv"), key=lambda p: p.stat().st_mtime) if path.is_dir() else []
    if not found:
        raise MTAError(f"Expected a metrics.csv (CSV logger) at or under `{path}`, found none")
    return found[-1]


def read_monitor_csv(path: str | Path, prefix: str | None = None) -> list[dict[str, float]]:
    """The monitor's records from a CSV logger file (or a run folder holding ``logs/.../metrics.csv``).

    Args:
        path: ``metrics.csv`` or a folder above it (the newest file under it is read).
        prefix: the logged prefix (``train/mta/monitor``); found from the ``grad_total_preclip`` column if None.

    Returns:
        Records as in :attr:`GradientMonitor.history`, one per logged step, in step order.
    """
    file = find_metrics_csv(path)
    with open(file, newline="") as handle:
        reader = csv.DictReader(handle)
        columns = list(reader.fieldnames or [])
        rows = list(reader)
    if prefix is None:
        found = [c for c in columns if c.removesuffix("_step").endswith("/grad_total_preclip")]
        if not found:
            raise MTAError(f"Expected monitor columns (`.../monitor/grad_total_preclip`) in `{file}`, found none. "
                           "HINT: train with `mta.monitor.every_n_steps=1`")
        prefix = found[0].removesuffix("_step").removesuffix("/grad_total_preclip")
    start = prefix.rstrip("/") + "/"
    by_step: dict[int, dict[str, float]] = {}
    for row in rows:
        values = {c.removesuffix("_step")[len(start):]: row[c] for c in columns
                  if c.startswith(start) and row.get(c) not in (None, "")}
        if not values or not row.get("step"):
            continue
        step = int(float(row["step"]))
        record = by_step.setdefault(step, {"step": float(step)})
        record.update({k: float(v) for k, v in values.items()})
    return [by_step[s] for s in sorted(by_step)]
