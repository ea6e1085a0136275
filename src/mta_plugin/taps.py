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
* one slot per step: the first call after :meth:`TapSet.arm` wins. Later calls
  in the same step (activation-checkpoint recomputation during backward, a
  second forward of the same module) are counted but never overwrite it;
* :meth:`TapSet.disarm` clears every slot, so no tensor outlives its step.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.utils.hooks import RemovableHandle

from mta_plugin.errors import TapError
from mta_plugin.selectors import Selector, describe_value


@dataclass(frozen=True)
class TapSpec:
    """Where a head reads its input: a module path and a selector on its output.

    Args:
        module: dotted path from the root module, list indices included
            (``"caption_head.visual_blocks.3"``); ``""`` is the root itself.
        select: an output selector, see :mod:`mta_plugin.selectors`.
    """

    module: str
    select: str = ""

    @classmethod
    def coerce(cls, value: TapSpec | Mapping[str, Any] | str, name: str) -> TapSpec:
        """Build a spec from a spec, a ``{module, select}`` mapping, or ``"path|selector"``."""
        if isinstance(value, TapSpec):
            return value
        if isinstance(value, str):
            path, _, select = value.partition("|")
            return cls(path.strip(), select.strip())
        if isinstance(value, Mapping):
            unknown = set(value) - {"module", "select"}
            if "module" not in value or unknown:
                raise TapError(
                    f"Expected tap `{name}` to have keys `module` (and optional `select`), "
                    f"got {sorted(value)}"
                )
            return cls(str(value["module"]), str(value.get("select") or ""))
        raise TapError(f"Expected tap `{name}` to be a mapping or a string, got {type(value).__name__}")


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
        self.fired = 0
        self.fired_without_grad = 0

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
        self.fired_without_grad = 0

    def _hook(self, module: nn.Module, args: Any, output: Any) -> None:
        if not self._owner.armed:
            return
        if not torch.is_grad_enabled():
            self.fired_without_grad += 1
            return
        self.fired += 1
        if self.fired == 1:
            self.value = self.selector(output, where=self.spec.module or "<root>")

    def get(self) -> Any:
        """The value captured in this step, or a :class:`TapError` saying why there is none."""
        if self.fired:
            return self.value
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

    def captured(self, names: Iterable[str] | None = None) -> dict[str, Any]:
        return {n: self.taps[n].get() for n in (names or self.taps)}

    def describe(self) -> str:
        return ", ".join(
            f"{t.name}={t.spec.module}{t.spec.select}"
            + (f" -> {describe_value(t.value)}" if t.fired else "")
            for t in self
        )
