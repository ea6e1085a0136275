"""Exact cost accounting of one training step: FLOPs by region and direction, and the bytes a step keeps.

Used by ``bench_mta_flops.py`` and its tests (``tests/benchmarks/``); not part of the wheel.

**FLOPs** are counted by :class:`StepLedger`, a ``torch.utils.flop_counter.FlopCounterMode`` whose counts go
to the *region* an operation belongs to instead of the module tree: a forward operation belongs to the
innermost :meth:`StepLedger.region` open when it runs; a backward operation to the region of the autograd node
it runs for (:meth:`StepLedger.mark` writes the region into ``node.metadata`` after the forward of a region). The
counter is PyTorch's own: matrix products, convolutions and attention, by PyTorch's formulas (a product of
``[m, k] @ [k, n]`` is ``2·m·k·n``); element-wise operations, norms, softmax and the optimizer's update count 0
there, for the stack and for MTA alike. Attention is counted on the math path (``SDPBackend.MATH``, which
the meta device takes anyway): forward ``QKᵀ`` and ``PV``, backward the four products of their gradients, so
the CPU and the meta device count the same step the same.

**Peak bytes** are the most bytes of tensors alive at once during the step (:attr:`StepLedger.peak_bytes`): every
tensor an operation inside the ledger creates is counted from its creation until its storage is freed (a
finalizer on the storage), on every device together; tensors made before the ledger (parameters, the batch) are
not counted, and neither are the allocator's caching and an operation's own scratch space. The difference of two
steps' peaks (MTA on and off) is what MTA adds at the step's worst moment, transients included.

**Kept bytes** are what a step keeps for its backward: every tensor that autograd saves during the forward
(``torch.autograd.graph.saved_tensors_hooks``), counted once per storage (a view counts its whole storage,
as the allocator does), parameters and buffers left out (they are counted as parameters), attributed to the
region that saved it first. Tensors that other references keep alive through the backward (the taps' slots)
are added with :meth:`StepLedger.keep`. Tensors first saved inside an attention call are flagged: a fused
kernel keeps other tensors than the math path, so a report can leave them out of a total as a lower bound.
The meta device works the same: a meta tensor has a storage with a size and no data.
"""

from __future__ import annotations

import contextlib
import weakref
from collections import defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

LABEL_KEY = "mta_cost_region"
"""The ``node.metadata`` key holding the region of an autograd node."""

_ACTIVE: list[StepLedger] = []


def active_ledger() -> StepLedger | None:
    """The innermost :class:`StepLedger` in use, if any (for code that builds graphs of its own)."""
    return _ACTIVE[-1] if _ACTIVE else None


def storage_key(tensor: torch.Tensor) -> tuple[str, int]:
    """``(device type, storage identity)``: equal for every view of one storage, on any device (meta too)."""
    return tensor.device.type, tensor.untyped_storage()._cdata


def tensor_bytes(tensors: Iterable[torch.Tensor]) -> int:
    """Bytes of the distinct storages behind ``tensors``."""
    seen: dict[tuple[str, int], int] = {}
    for t in tensors:
        seen.setdefault(storage_key(t), t.untyped_storage().nbytes())
    return sum(seen.values())


@dataclass
class Saved:
    """One storage kept for the backward."""

    nbytes: int
    region: str
    device: str
    attention: bool = False


@dataclass
class RegionCost:
    """FLOPs and kept bytes of one region."""

    forward_flops: int = 0
    backward_flops: int = 0
    saved_bytes: int = 0
    attention_bytes: int = 0
    kept_bytes: int = 0
    ops: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    @property
    def flops(self) -> int:
        return self.forward_flops + self.backward_flops

    @property
    def bytes(self) -> int:
        """Everything this region keeps: saved tensors (attention's included) and tensors kept by reference."""
        return self.saved_bytes + self.kept_bytes


class StepLedger(FlopCounterMode):
    """FLOPs by region and direction, and the bytes kept for the backward by region (see the module docstring).

    Args:
        exclude: tensors whose storages are not activations (parameters, buffers, frozen weights held
            elsewhere): a saved reference to them costs nothing extra.
        default_region: the region of operations outside any :meth:`region`.

    Example:
        >>> lin = torch.nn.Linear(4, 3)
        >>> x = torch.randn(5, 4)
        >>> with StepLedger(exclude=lin.parameters()) as ledger:
        ...     y = lin(x)
        ...     _ = ledger.mark(y)
        ...     y.sum().backward()
        >>> cost = ledger.cost()["stack"]
        >>> cost.forward_flops, cost.backward_flops   # 2·5·4·3 forward; the weight gradient only
        (120, 120)
    """

    def __init__(self, exclude: Iterable[torch.Tensor] = (), default_region: str = "stack") -> None:
        if not callable(getattr(FlopCounterMode, "_count_flops", None)):
            raise RuntimeError(
                "Expected torch.utils.flop_counter.FlopCounterMode to have `_count_flops` (torch >= 2.4), "
                f"got torch {torch.__version__} without it"
            )
        super().__init__(display=False)
        self._exclude = {storage_key(t) for t in exclude}
        self._regions = [default_region]
        self._costs: dict[str, RegionCost] = defaultdict(RegionCost)
        self._saved: dict[tuple[str, int], Saved] = {}
        self._kept: dict[tuple[str, int], Saved] = {}
        self._live: dict[tuple[str, int], tuple[int, weakref.finalize]] = {}
        self._live_bytes = 0
        self.peak_bytes = 0
        """The most bytes of tensors created inside the ledger alive at once (see the module docstring)."""
        self.peak_region = ""
        """The region running when :attr:`peak_bytes` was reached (``"backward"`` during the backward)."""
        self._counting = False
        self._in_attention = 0
        self._stack = contextlib.ExitStack()

    # ------------------------------------------------------------ regions
    @property
    def current(self) -> str:
        return self._regions[-1]

    @contextlib.contextmanager
    def region(self, name: str) -> Iterator[None]:
        """Count the forward operations of the block under ``name``.

        The block's autograd nodes get ``name`` too when :meth:`mark` is called on its outputs
        (inside the block, or after it with ``name``).
        """
        self._regions.append(name)
        try:
            yield
        finally:
            self._regions.pop()

    def mark(self, outputs: Any, name: str | None = None) -> int:
        """Write ``name`` (default: the current region) into every unmarked autograd node behind ``outputs``.

        The walk stops at nodes already marked, so mark the inner regions first. Returns how many nodes were marked.
        """
        name = name or self.current
        frontier = [t.grad_fn for t in _tensors(outputs) if t.grad_fn is not None]
        marked = 0
        while frontier:
            node = frontier.pop()
            if node is None or LABEL_KEY in node.metadata:
                continue
            node.metadata[LABEL_KEY] = name
            marked += 1
            frontier.extend(parent for parent, _ in node.next_functions if parent is not None)
        return marked

    # ------------------------------------------------------------ counting
    def _count_flops(self, func_packet: Any, out: Any, args: Any, kwargs: Any) -> Any:
        if func_packet in self.flop_registry:
            flops = self.flop_registry[func_packet](*args, **kwargs, out_val=out)
            node = torch._C._current_autograd_node()
            if node is None:
                cost = self._costs[self.current]
                cost.forward_flops += flops
            else:
                cost = self._costs[node.metadata.get(LABEL_KEY, "unmarked")]
                cost.backward_flops += flops
            cost.ops[str(func_packet)] += flops
        if self._counting:
            self._track(out)
        return out

    def _track(self, out: Any) -> None:
        for tensor in torch.utils._pytree.tree_leaves(out):
            if not isinstance(tensor, torch.Tensor) or tensor.layout != torch.strided:
                continue
            storage = tensor.untyped_storage()
            key = (tensor.device.type, storage._cdata)
            if key in self._live or key in self._exclude:
                continue
            nbytes = storage.nbytes()
            self._live[key] = (nbytes, weakref.finalize(storage, self._free, key))
            self._live_bytes += nbytes
            if self._live_bytes > self.peak_bytes:
                self.peak_bytes = self._live_bytes
                self.peak_region = "backward" if torch._C._current_autograd_node() is not None else self.current

    def _free(self, key: tuple[str, int]) -> None:
        entry = self._live.pop(key, None)
        if entry is not None:
            self._live_bytes -= entry[0]

    def untrack(self, tensors: Any) -> None:
        """Stop counting the storages of ``tensors`` as alive (stand-ins that the real step would not hold)."""
        for t in _tensors(tensors):
            entry = self._live.pop(storage_key(t), None)
            if entry is not None:
                entry[1].detach()
                self._live_bytes -= entry[0]

    @property
    def live_bytes(self) -> int:
        """Bytes of the tensors created inside the ledger that are alive now."""
        return self._live_bytes

    def _pack(self, tensor: torch.Tensor) -> torch.Tensor:
        if isinstance(tensor, torch.Tensor) and tensor.layout == torch.strided:
            key = storage_key(tensor)
            if key not in self._exclude and key not in self._saved:
                # a saved storage lives until the backward: no other storage takes its address before then
                nbytes = tensor.untyped_storage().nbytes()
                self._saved[key] = Saved(nbytes, self.current, tensor.device.type, self._in_attention > 0)
        return tensor

    def keep(self, tensors: Any, name: str) -> int:
        """Count the storages of ``tensors`` as kept by ``name`` (held by reference through the backward) where no
        saved tensor or parameter holds them already. Returns the bytes added."""
        added = 0
        for t in _tensors(tensors):
            key = storage_key(t)
            if key in self._exclude or key in self._saved or key in self._kept:
                continue
            nbytes = t.untyped_storage().nbytes()
            self._kept[key] = Saved(nbytes, name, t.device.type)
            added += nbytes
        return added

    def _attention(self, original: Any) -> Any:
        def counted(*args: Any, **kwargs: Any) -> Any:
            self._in_attention += 1
            try:
                return original(*args, **kwargs)
            finally:
                self._in_attention -= 1

        return counted

    def __enter__(self) -> StepLedger:
        functional = torch.nn.functional
        original = functional.scaled_dot_product_attention
        self._stack.enter_context(sdpa_kernel(SDPBackend.MATH))
        self._stack.enter_context(torch.autograd.graph.saved_tensors_hooks(self._pack, lambda t: t))
        functional.scaled_dot_product_attention = self._attention(original)
        self._stack.callback(setattr, functional, "scaled_dot_product_attention", original)
        super().__enter__()
        _ACTIVE.append(self)
        self._counting = True
        return self

    def __exit__(self, *exc: Any) -> None:
        self._counting = False
        for _, finalizer in self._live.values():
            finalizer.detach()
        _ACTIVE.remove(self)
        super().__exit__(*exc)
        self._stack.close()

    # ------------------------------------------------------------ results
    def cost(self) -> dict[str, RegionCost]:
        """Per region: FLOPs (forward, backward, by operation) and bytes (saved, attention's part, kept)."""
        costs = {
            name: RegionCost(c.forward_flops, c.backward_flops, ops=dict(c.ops)) for name, c in self._costs.items()
        }
        for saved in self._saved.values():
            cost = costs.setdefault(saved.region, RegionCost())
            cost.saved_bytes += saved.nbytes
            cost.attention_bytes += saved.nbytes if saved.attention else 0
        for kept in self._kept.values():
            costs.setdefault(kept.region, RegionCost()).kept_bytes += kept.nbytes
        return costs


def _tensors(value: Any) -> list[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        return [value]
    if isinstance(value, dict):
        return [t for v in value.values() for t in _tensors(v)]
    if isinstance(value, (list, tuple)):
        return [t for v in value for t in _tensors(v)]
    if hasattr(value, "__dataclass_fields__"):
        return [t for name in value.__dataclass_fields__ for t in _tensors(getattr(value, name))]
    logits = getattr(value, "logits", None)  # a Hugging Face ModelOutput
    return [logits] if isinstance(logits, torch.Tensor) else []


def parameter_bytes(params: Iterable[torch.Tensor]) -> dict[str, int]:
    """Bytes of parameters and what training adds to them, counted once per storage.

    ``params`` (the parameters' bytes), ``trainable`` (of those that require grad), ``grads`` (one gradient
    of each trainable parameter, in its dtype) and ``adamw`` (AdamW's two moments of each, in its dtype).
    """
    params = list(params)
    total = tensor_bytes(params)
    trainable = tensor_bytes(p for p in params if p.requires_grad)
    return {"params": total, "trainable": trainable, "grads": trainable, "adamw": 2 * trainable}
