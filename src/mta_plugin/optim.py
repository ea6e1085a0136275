"""The optimizer side of MTA: the heads' parameters told from the model's, their groups, clipping and the watch.

* :func:`split_parameters` — the one rule that tells the MTA heads' parameters from the model's (by identity);
  the controller, the Lightning mixin, the mmengine constructor and the gradient monitor all use it.
* :func:`param_groups` — the model's group, then the heads' (``name: "mta"``), with only the given settings.
* :func:`clip_apart` — clip the model's gradients and the heads' gradients, each by its own norm.
* :class:`OptimizerWatch` — notices an optimizer that updates the model but none of the heads.
"""

from __future__ import annotations

import warnings
import weakref
from collections.abc import Iterable, Mapping
from typing import Any

import torch
from torch import nn
from torch.optim.optimizer import register_optimizer_step_post_hook

from mta_plugin.errors import MTAWarning


def split_parameters(
    params: Iterable[nn.Parameter], heads: Iterable[nn.Parameter]
) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """``params`` split into (the model's, the heads'): a parameter is the heads' when it is one of ``heads``.

    Both lists keep the order of ``params`` (so the model's list is the very list a run without MTA would
    clip or optimize).

    Example:
        >>> model, head = nn.Linear(2, 2), nn.Linear(2, 1)
        >>> own, heads = split_parameters([*model.parameters(), *head.parameters()], head.parameters())
        >>> len(own), len(heads), heads[0] is head.weight
        (2, 2, True)
    """
    head_ids = {id(p) for p in heads}
    own: list[nn.Parameter] = []
    found: list[nn.Parameter] = []
    for p in params:
        (found if id(p) in head_ids else own).append(p)
    return own, found


def param_groups(
    params: Iterable[nn.Parameter],
    heads: Iterable[nn.Parameter],
    given: Mapping[str, Any],
    heads_own: Mapping[str, Any],
) -> list[dict[str, Any]]:
    """The model's trainable ``params`` (the heads moved out) with ``given``, then the heads' with ``heads_own`` too."""
    trainable_heads = [p for p in heads if p.requires_grad]
    own, _ = split_parameters((p for p in params if p.requires_grad), trainable_heads)
    groups: list[dict[str, Any]] = [{"params": own, **given}]
    if trainable_heads:
        groups.append({"params": trainable_heads, **given, **heads_own, "name": "mta"})
    return groups


def clip_apart(
    params: Iterable[nn.Parameter], heads: Iterable[nn.Parameter], max_norm: float, norm_type: float = 2.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Clip the gradients of ``params`` (the heads left out) and of ``heads``, each by its own total norm.

    Returns:
        The total norms before clipping: (model, heads).
    """
    heads = list(heads)
    own, _ = split_parameters(params, heads)
    own_norm = torch.nn.utils.clip_grad_norm_(own, max_norm, norm_type=norm_type)
    heads_norm = torch.nn.utils.clip_grad_norm_(heads, max_norm, norm_type=norm_type)
    return own_norm, heads_norm


class OptimizerWatch:
    """Notices, by the second step, an optimizer that updates the model but none of the MTA heads.

    "Updated" means: held by a ``torch.optim.Optimizer`` that stepped (seen through the
    global step post-hook, which also covers fused optimizers that leave the version
    counters alone), or changed in place (the tensor's version counter moved: manual
    SGD and optimizers outside ``torch.optim``). Checked from one :meth:`check_and_warn` to the next
    (the controller checks at every ``compute``); the watch starts at the first check, :meth:`close`
    stops it (a later check starts it afresh), and it ends for good once it has decided.
    """

    def __init__(self, model: nn.Module, heads: list[nn.Parameter]) -> None:
        self.model, self.all_heads = model, heads
        self.done = False
        self._handle: Any = None

    def _start(self) -> None:
        self.heads = [p for p in self.all_heads if p.requires_grad]
        self.others, _ = split_parameters((p for p in self.model.parameters() if p.requires_grad), self.all_heads)
        self.stepped: set[int] = set()
        self.versions: tuple[list[int], list[int]] | None = None
        self.done = not self.heads or not self.others
        ref = weakref.ref(self)

        def on_step(optimizer: torch.optim.Optimizer, args: Any, kwargs: Any) -> None:
            watch = ref()
            if watch is not None:
                watch.stepped.update(id(p) for g in optimizer.param_groups for p in g["params"])

        self._handle = register_optimizer_step_post_hook(on_step)

    def check_and_warn(self, stacklevel: int = 2) -> None:
        """Warn (an :class:`~mta_plugin.errors.MTAWarning`, once) if the last optimizer step left the heads alone."""
        if self.done:
            return
        if self._handle is None:
            self._start()
        message = self._check()
        if self.done:
            self.close()
        if message is not None:
            warnings.warn(message, MTAWarning, stacklevel=stacklevel)

    def _check(self) -> str | None:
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
        """Stop watching (the step hook removed); a later :meth:`check_and_warn` starts afresh unless it decided."""
        if self._handle is not None:
            self._handle.remove()
            self._handle = None
