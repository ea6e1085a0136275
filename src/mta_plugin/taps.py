"""Feature taps: forward hooks on modules named by dotted path.

A :class:`Tap` watches one module of the user's model and keeps the selected
part of its output for the current training step. A :class:`TapSet` owns all
taps of one model: it resolves every path first (so nothing is registered when
one path is wrong), registers the hooks, arms them for a step and removes
exactly its own hooks again.

Capture rules, chosen so that a captured tensor is always the one connected to
the loss being built:

* a tap captures only while its :class:`TapSet` is *armed* (one training step)
  and ``torch.is_grad_enabled()``;
* one slot per step, filled by the call the tap's *call policy* names
  (``call: first | last | <index>``). Without a policy the module must run once
  per step: a second call (a decoy of the same shape, a second forward) makes
  :meth:`Tap.get` raise :class:`TapError` naming the module and the count;
* calls during backward (activation-checkpoint recomputation) are counted
  apart and never fill or overwrite the slot;
* :meth:`TapSet.disarm` clears every slot, so no tensor outlives its step; :meth:`TapSet.release`
  (what :meth:`mta_plugin.core.MTA.compute` calls once the heads have read the slots) drops the captured
  tensors earlier, so the slots do not keep them alive through the backward (a step's caption logits
  ``[M, T, V]`` are the largest: 1.07 GB in bf16 at ``[8, 524, 128256]``).
"""

from __future__ import annotations

import difflib
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.utils.hooks import RemovableHandle

from mta_plugin.errors import TapError
from mta_plugin.selectors import Selector, describe_value

CallPolicy = str | int | None
_SPEC_KEYS = ("module", "select", "call")


@dataclass(frozen=True)
class TapSpec:
    """Where a head reads its input: a module path, a selector on its output, and which call counts.

    Args:
        module: dotted path from the root module, list indices included
            (``"caption_head.visual_blocks.3"``); ``""`` is the root itself.
        select: an output selector, see :mod:`mta_plugin.selectors`.
        call: which call of the module in a training step the tap keeps:
            ``"first"``, ``"last"`` or an index (``0`` = first, ``-1`` = last), or
            ``"all"``: the selected output of every call of the step concatenated
            along dim 0 in call order (a captioner called once per sample, as
            TOD3Cap's LLaMA adapter is: the step's rows are sample 0's objects, then
            sample 1's, ...; tensors whose other dims differ between calls, e.g.
            caption logits of different lengths ``[n_i, T_i, V]``, are right-padded
            with zeros to the largest size, where the caption mask must be False).
            ``None`` (the default) expects exactly one call per step and refuses
            a second one, so that a decoy call can never be aligned silently.
    """

    module: str
    select: str = ""
    call: CallPolicy = None

    def __post_init__(self) -> None:
        check_call_policy(self.call, f"call of tap `{self.module}`")

    @classmethod
    def coerce(cls, value: TapSpec | Mapping[str, Any] | str, name: str) -> TapSpec:
        """Build a spec from a spec, a ``{module, select, call}`` mapping, or ``"path|selector[|call]"``."""
        if isinstance(value, TapSpec):
            return value
        if isinstance(value, str):
            path, _, rest = value.partition("|")
            select, _, call = rest.partition("|")
            return cls(path.strip(), select.strip(), _parse_call(call.strip(), name))
        if isinstance(value, Mapping):
            unknown = set(value) - set(_SPEC_KEYS)
            if "module" not in value or unknown:
                raise TapError(
                    f"Expected tap `{name}` to have keys `module` (and optional `select`, `call`), "
                    f"got {sorted(value)}"
                )
            call = value.get("call")
            check_call_policy(call, f"{name}.call")
            return cls(str(value["module"]), str(value.get("select") or ""), call)
        raise TapError(f"Expected tap `{name}` to be a mapping or a string, got {type(value).__name__}")


def check_call_policy(call: Any, name: str) -> None:
    """Refuse a call policy that is not ``None``, ``"first"``, ``"last"``, ``"all"`` or an int."""
    if call is None or call in ("first", "last", "all"):
        return
    if isinstance(call, int) and not isinstance(call, bool):
        return
    raise TapError(f"Expected `{name}` to be 'first', 'last', 'all' or an int call index, got {call!r}")


def _parse_call(text: str, name: str) -> CallPolicy:
    if not text:
        return None
    try:
        return int(text)
    except ValueError:
        check_call_policy(text, f"{name} (third `|` field)")
        return text


def resolve_module(root: nn.Module, path: str) -> nn.Module:
    """Return the submodule at ``path`` or raise :class:`TapError` listing the closest names."""
    if path == "":
        return root
    try:
        return root.get_submodule(path)
    except AttributeError:
        names = [n for n, _ in root.named_modules() if n]
        close = difflib.get_close_matches(path, names, n=5, cutoff=0.4)
        prefix = path.rsplit(".", 1)[0] if "." in path else ""
        children = [n for n in names if n.startswith(prefix + ".") and n.count(".") == path.count(".")]
        hint = close or children[:5] or names[:5]
        raise TapError(
            f"No module at tap path `{path}` in {type(root).__name__}. Closest module names: "
            f"{', '.join(f'`{h}`' for h in hint) or '(the model has no submodules)'}. "
            "HINT: `mta-inspect` prints every module path with its output type."
        ) from None


class Tap:
    """One forward hook with a one-step slot. Created and owned by :class:`TapSet`."""

    def __init__(self, name: str, spec: TapSpec, module: nn.Module, owner: TapSet) -> None:
        self.name = name
        self.spec = spec
        self.module = module
        self.selector = Selector(spec.select)
        self._owner = owner
        self._handle: RemovableHandle | None = None
        self.value: Any = None
        self.fired = 0  # calls with grad enabled, recomputation during backward included
        self.calls = 0  # of those, the step's own forward calls (what the call policy counts)
        self.recomputed = 0  # of those, calls during backward (activation-checkpoint recomputation)
        self.fired_without_grad = 0
        self.released = False  # the step's capture was dropped after the heads read it (TapSet.release)
        self._recent: deque[Any] = deque(maxlen=_keep_last(spec.call))
        self._every: list[Any] = []  # call: all

    @property
    def attached(self) -> bool:
        return self._handle is not None

    def attach(self) -> None:
        if self._handle is None:
            self._handle = self.module.register_forward_hook(self._hook)

    def remove(self) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None

    def clear(self) -> None:
        self.value = None
        self.fired = 0
        self.calls = 0
        self.recomputed = 0
        self.fired_without_grad = 0
        self.released = False
        self._recent.clear()
        self._every.clear()

    def release(self) -> None:
        """Drop this step's captured tensors (the counts stay); a later :meth:`get` in the step raises."""
        self.value = None
        self._recent.clear()
        self._every.clear()
        self.released = self.calls > 0

    def _hook(self, module: nn.Module, args: Any, output: Any) -> None:
        if not self._owner.armed:
            return
        if not torch.is_grad_enabled():
            self.fired_without_grad += 1
            return
        self.fired += 1
        if torch._C._current_graph_task_id() != -1:
            # Running inside backward: activation-checkpoint recomputation, never the step's own call.
            self.recomputed += 1
            return
        index = self.calls
        self.calls += 1
        call = self.spec.call
        if call == "all":
            self._every.append(self.selector(output, where=self.spec.module or "<root>"))
        elif _keep_last(call):
            self._recent.append(self.selector(output, where=self.spec.module or "<root>"))
        elif index == (0 if call in (None, "first") else call):
            self.value = self.selector(output, where=self.spec.module or "<root>")

    def get(self) -> Any:
        """The value captured in this step, or a :class:`TapError` saying why there is none."""
        if self.released:
            raise TapError(
                f"Tap `{self.name}` on `{self.spec.module}` was read after `MTA.compute` released this step's "
                "capture (its tensors are not kept through the backward). HINT: call `MTA.compute` once per "
                "training step."
            )
        if self.calls:
            return self._chosen()
        if self.fired_without_grad:
            raise TapError(
                f"Tap `{self.name}` on `{self.spec.module}` fired only with grad disabled this step. "
                "HINT: activation checkpointing with `use_reentrant=True` runs the first forward "
                "under no_grad; use `use_reentrant=False` or tap a module outside the checkpoint."
            )
        if not self._owner.armed:
            raise TapError(
                f"Tap `{self.name}` was read outside a training step. HINT: the MTA callback arms "
                "taps in `on_train_batch_start`; outside Lightning wrap the step in `taps.step()`."
            )
        raise TapError(
            f"Tap `{self.name}` on `{self.spec.module}` did not fire during this training step: "
            "the module was not called by the forward pass (check the path, and that the "
            "captioning branch runs in training)."
        )

    def _chosen(self) -> Any:
        call, where = self.spec.call, f"`{self.spec.module or '<root>'}` (tap `{self.name}`)"
        if call is None and self.calls > 1:
            raise TapError(
                f"Expected module {where} to run once per training step, but it ran {self.calls} times: "
                "MTA cannot tell which call to align. HINT: say which call the tap keeps with "
                "`call: first`, `call: last` or `call: <index>` in the tap spec, e.g. "
                f"{{module: '{self.spec.module}', select: '{self.spec.select}', call: last}}."
            )
        if call == "all":
            return _concat_calls(self._every, where)
        if _keep_last(call):
            if len(self._recent) < _keep_last(call):
                raise TapError(self._too_few(where))
            return self._recent[0]
        if isinstance(call, int) and call >= self.calls:
            raise TapError(self._too_few(where))
        return self.value

    def _too_few(self, where: str) -> str:
        return (
            f"Expected module {where} to run at least {_calls_needed(self.spec.call)} times this training step "
            f"(`call: {self.spec.call}`), but it ran {self.calls} times."
        )


def _concat_calls(values: list[Any], where: str) -> torch.Tensor:
    """The rows of every call in call order: ``torch.cat`` along dim 0, right-padding other dims with zeros."""
    if not all(isinstance(v, torch.Tensor) for v in values):
        kinds = sorted({type(v).__name__ for v in values})
        raise TapError(f"Expected every call of {where} to select a tensor for `call: all`, got {kinds}")
    if len({v.dim() for v in values}) != 1 or values[0].dim() == 0:
        raise TapError(
            f"Expected every call of {where} to select a tensor with the same number of dims (>= 1) for `call: all`, "
            f"got shapes {[tuple(v.shape) for v in values]}"
        )
    if len(values) == 1:
        return values[0]
    widest = [max(v.shape[d] for v in values) for d in range(1, values[0].dim())]
    padded = []
    for v in values:
        pad: list[int] = []
        for d in reversed(range(1, v.dim())):
            pad += [0, widest[d - 1] - v.shape[d]]
        padded.append(torch.nn.functional.pad(v, pad) if any(pad) else v)
    return torch.cat(padded, dim=0)


def _keep_last(call: CallPolicy) -> int:
    """How many of the most recent calls a policy needs to remember (0: it keeps one fixed call)."""
    if call == "last":
        return 1
    if isinstance(call, int) and call < 0:
        return -call
    return 0


def _calls_needed(call: CallPolicy) -> int:
    if isinstance(call, int):
        return -call if call < 0 else call + 1
    return 1


class TapSet:
    """All taps of one model. Resolve everything first, then register; remove only our own hooks.

    Example:
        >>> net = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
        >>> taps = TapSet(net, {"hidden": TapSpec("1"), "out": TapSpec("2", "[:, 0]")})
        >>> taps.attach()
        >>> with taps.step():
        ...     _ = net(torch.ones(5, 3))
        ...     taps["out"].get().shape
        torch.Size([5])
        >>> taps.detach(); taps.num_hooks()
        0
    """

    def __init__(self, root: nn.Module, specs: Mapping[str, TapSpec]) -> None:
        self.root = root
        # Resolve every path before anything is registered (PEFT-style validation first).
        resolved = {name: resolve_module(root, spec.module) for name, spec in specs.items()}
        self.taps: dict[str, Tap] = {
            name: Tap(name, spec, resolved[name], self) for name, spec in specs.items()
        }
        self.armed = False

    def __getitem__(self, name: str) -> Tap:
        return self.taps[name]

    def __iter__(self) -> Iterator[Tap]:
        return iter(self.taps.values())

    @property
    def attached(self) -> bool:
        return any(t.attached for t in self)

    def attach(self) -> None:
        """Register every hook; a no-op for hooks already registered."""
        try:
            for tap in self:
                tap.attach()
        except Exception:
            self.detach()
            raise

    def detach(self) -> None:
        """Remove every hook this set registered (and nothing else) and clear the slots."""
        for tap in self:
            tap.remove()
        self.disarm()

    def num_hooks(self) -> int:
        return sum(t.attached for t in self)

    def arm(self) -> None:
        """Start a step: clear every slot and start capturing."""
        for tap in self:
            tap.clear()
        self.armed = True

    def disarm(self) -> None:
        """End a step: stop capturing and drop every captured tensor."""
        self.armed = False
        for tap in self:
            tap.clear()

    @contextmanager
    def step(self) -> Iterator[TapSet]:
        """Arm for the duration of one training step, even if the step raises."""
        self.arm()
        try:
            yield self
        finally:
            self.disarm()

    def release(self) -> None:
        """Drop every captured tensor of this step but stay armed: what :meth:`disarm` does to the slots, early.

        :meth:`mta_plugin.core.MTA.compute` calls it after the heads have read the slots: the heads' graph keeps
        what their backward needs, so the slots need not keep the captured tensors (the step's caption logits
        among them) alive until the step ends, after the backward (the Lightning callback disarms in
        ``on_train_batch_end``). Later calls of a tapped module in the step are still counted.
        """
        for tap in self:
            tap.release()

    def captured(self, names: Iterable[str] | None = None) -> dict[str, Any]:
        return {n: self.taps[n].get() for n in (names or self.taps)}

    def describe(self) -> str:
        return ", ".join(
            f"{t.name}={t.spec.module}{t.spec.select}"
            + (f" (call {t.spec.call})" if t.spec.call is not None else "")
            + (f" -> {describe_value(t.value)}" if t.calls and t.value is not None else "")
            for t in self
        )
