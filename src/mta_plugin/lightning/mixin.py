"""``MTAMixin``: the few methods a LightningModule needs to add the alignment loss and export bare.

Put it before ``LightningModule`` in the bases::

    class MyStack(MTAMixin, L.LightningModule):
        def training_step(self, batch, batch_idx):
            out = self.stack.forward_train(batch)
            loss = out.loss_det + out.loss_lm
            return loss + self.mta_loss(captions=..., query_index=..., caption_mask=...)

The heads are attached by :class:`~mta_plugin.lightning.MTACallback` (in
``setup``); without it, or with ``mta.enabled: false``, :meth:`mta_loss` returns
an exact zero and the run is the baseline.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

from mta_plugin.core import MTA, get_mta, optimizer_param_groups
from mta_plugin.export import detached, export_program, inference_state_dict
from mta_plugin.optim import split_parameters


class MTAMixin:
    """Adds :meth:`mta_loss`, optimizer parameter groups and bare export to a LightningModule."""

    @property
    def mta_controller(self) -> MTA | None:
        """The attached :class:`~mta_plugin.core.MTA` controller, or None when MTA is off."""
        return get_mta(self)  # type: ignore[arg-type]

    def mta_loss(
        self,
        captions: Sequence[str] | None = None,
        text_embeddings: torch.Tensor | None = None,
        query_index: torch.Tensor | None = None,
        caption_mask: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        batch_size: int | None = None,
        **inputs: Any,
    ) -> torch.Tensor:
        """``λ1·L_BLA + λ2·L_DCA`` for this training step, logged through the configured logger.

        Args are those of :meth:`mta_plugin.core.MTA.compute` (``inputs``: the step inputs an objective
        declares); ``batch_size`` is passed to ``self.log`` (default: the number of captioned objects).
        Returns an exact zero when MTA is not attached (baseline runs).
        """
        mta = self.mta_controller
        device = self.device  # type: ignore[attr-defined]
        if mta is None or not mta.attached:
            return torch.zeros((), device=device)
        out = mta.compute(captions, text_embeddings, query_index, caption_mask, valid, **inputs)
        prefix = mta.config.log_prefix
        size = batch_size if batch_size is not None else max(out.num_objects, 1)
        values: dict[str, Any] = {"loss": out.loss.detach(), **mta.diagnostics(out)}
        self.log_dict(  # type: ignore[attr-defined]
            {f"{prefix}/{k}": v for k, v in values.items()}, batch_size=size, on_step=True, on_epoch=True
        )
        return out.loss

    def mta_step_inputs(self, available: Mapping[str, Any]) -> dict[str, Any]:
        """The entries of ``available`` that an enabled objective declares as a step input (its ``step_inputs``).

        A training step that has more per-object tensors than ``mta_loss``'s named arguments offers them all
        (``self.mta_loss(..., **self.mta_step_inputs(targets))``); only the declared ones go to
        :meth:`mta_plugin.core.MTA.compute`. Empty when MTA is not attached.
        """
        mta = self.mta_controller
        declared = set() if mta is None else {k for o in mta.objectives for k in o.step_inputs}
        return {k: v for k, v in available.items() if k in declared}

    def clip_gradients(
        self,
        optimizer: torch.optim.Optimizer,
        gradient_clip_val: float | None = None,
        gradient_clip_algorithm: str | None = None,
    ) -> None:
        """Lightning's gradient clipping, with the MTA heads clipped apart from the model.

        Lightning clips by one norm over every parameter of the optimizer. With the heads in the
        optimizer that norm includes their gradient, so MTA would change how hard the stack is
        clipped — even with ``λ1 = λ2 = 0`` the stack would not train bitwise as without MTA. Here
        the optimizer's groups without the heads are clipped first (the very list, in the very
        order, that the run without MTA clips), then the heads alone, with the same value and
        algorithm. A ``configure_gradient_clipping`` of yours that calls ``self.clip_gradients``
        gets the same behaviour.
        """
        mta = self.mta_controller
        if mta is None or not mta.attached:
            super().clip_gradients(optimizer, gradient_clip_val, gradient_clip_algorithm)  # type: ignore[misc]
            return
        own, heads = split_parameters((p for g in optimizer.param_groups for p in g["params"]), mta.parameters())
        with _param_groups_only(optimizer, own):
            super().clip_gradients(optimizer, gradient_clip_val, gradient_clip_algorithm)  # type: ignore[misc]
        with _param_groups_only(optimizer, heads) as kept:
            if kept:
                super().clip_gradients(optimizer, gradient_clip_val, gradient_clip_algorithm)  # type: ignore[misc]

    def mta_optimizer_param_groups(
        self,
        lr: float | None = None,
        weight_decay: float | None = None,
        params: Sequence[torch.nn.Parameter] | None = None,
    ) -> list[dict[str, Any]]:
        """Parameter groups: the model's trainable parameters, then the heads with ``mta.lr`` / ``mta.weight_decay``.

        Only the hyper-parameters given here are written into the groups; the rest are
        the optimizer's own defaults, so with MTA off the run is exactly
        ``Optimizer(self.parameters(), lr)``. See :func:`mta_plugin.core.optimizer_param_groups`.
        """
        return optimizer_param_groups(self, lr, weight_decay, params)  # type: ignore[arg-type]

    def mta_inference_state_dict(self) -> dict[str, torch.Tensor]:
        """State dict of the bare model: loads with ``strict=True`` into the model built without MTA."""
        return inference_state_dict(self)  # type: ignore[arg-type]

    def mta_export_program(self, *args: Any, **kwargs: Any) -> torch.export.ExportedProgram:
        """``torch.export`` of the bare model (hooks and heads removed, then restored)."""
        return export_program(self, args, kwargs)  # type: ignore[arg-type]

    def to_onnx(self, file_path: str | Path, input_sample: Any = None, **kwargs: Any) -> Any:
        """Lightning's ``to_onnx`` on the bare model: MTA is detached for the export, then restored."""
        with detached(self):  # type: ignore[arg-type]
            return super().to_onnx(file_path, input_sample, **kwargs)  # type: ignore[misc]


@contextmanager
def _param_groups_only(optimizer: Any, keep: Sequence[torch.nn.Parameter]) -> Iterator[int]:
    """Show ``optimizer.param_groups`` with only the parameters in ``keep``, for the block's duration.

    The list is edited in place (a ``LightningOptimizer`` shares it with the optimizer it wraps) and put
    back whole afterwards, also on error. Yields how many parameters are shown.
    """
    kept_ids = {id(p) for p in keep}
    groups = optimizer.param_groups
    saved = list(groups)
    shown = []
    for group in saved:
        params = [p for p in group["params"] if id(p) in kept_ids]
        if params:
            shown.append({**group, "params": params})
    groups[:] = shown
    try:
        yield sum(len(g["params"]) for g in shown)
    finally:
        groups[:] = saved
