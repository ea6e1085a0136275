"""mmcv 1.x runner hooks for MTA, registered in ``mmcv.runner.HOOKS`` when this module is imported.

Imported by :mod:`mta_plugin.integrations.mmcv` when mmcv 1.x is installed (name that module in
``custom_imports``); importing this one without mmcv 1.x raises ``ImportError``.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path
from typing import Any

import torch
from mmcv.parallel import is_module_wrapper
from mmcv.runner import HOOKS, CheckpointHook, Fp16OptimizerHook, OptimizerHook, get_dist_info, master_only
from mmcv.runner.checkpoint import get_state_dict, weights_to_cpu
from torch import nn

from mta_plugin._fileio import atomic_open
from mta_plugin.core import MTA, get_mta
from mta_plugin.errors import MTAWarning
from mta_plugin.integrations._rng import rng_state, set_rng_state

RNG_META_KEY = "mta_rng_state"
"""Key of ``runner.meta`` (and so of each checkpoint's ``meta``) holding every rank's random state, by rank."""


def _bare_module(model: nn.Module) -> nn.Module:
    return model.module if is_module_wrapper(model) else model


def _controller(runner: Any) -> MTA | None:
    return get_mta(_bare_module(runner.model))


class _ClipHeadsApart:
    """Mixin of mmcv's optimizer hooks: ``grad_clip`` clips the stack and the MTA heads each by its own norm.

    mmcv's ``OptimizerHook.clip_grads(runner.model.parameters())`` takes one norm over every parameter, the
    heads' included: the heads' gradient then changes how hard the detector is clipped, and even with
    λ1 = λ2 = 0 the detector no longer trains as it does without MTA (the norm is summed over a longer
    list). Here the stack's parameters, the very list in the very order that the run without MTA clips,
    are clipped first (logged as ``grad_norm``, as mmcv does), then the heads alone with the same
    ``grad_clip`` settings (logged as ``mta_grad_norm``). Without an attached controller it is mmcv's hook.
    """

    def before_run(self, runner: Any) -> None:
        super().before_run(runner)  # type: ignore[misc]
        self._runner = runner

    def clip_grads(self, params: Any) -> torch.Tensor | None:
        mta = _controller(self._runner)
        if mta is None or not mta.attached:
            return super().clip_grads(params)  # type: ignore[misc]
        head_ids = {id(p) for p in mta.parameters()}
        params = list(params)
        heads_norm = super().clip_grads([p for p in params if id(p) in head_ids])  # type: ignore[misc]
        if heads_norm is not None:
            self._runner.log_buffer.update({"mta_grad_norm": float(heads_norm)},
                                           self._runner.outputs["num_samples"])
        return super().clip_grads([p for p in params if id(p) not in head_ids])  # type: ignore[misc]


@HOOKS.register_module()
class MTAOptimizerHook(_ClipHeadsApart, OptimizerHook):
    """mmcv's ``OptimizerHook`` whose ``grad_clip`` clips the detector and the MTA heads apart.

    ``optimizer_config = dict(type='MTAOptimizerHook', grad_clip=dict(max_norm=35, norm_type=2))``
    (TOD3Cap's ``grad_clip``). With it, λ1 = λ2 = 0 trains the detector bitwise as the run without MTA
    with mmcv's ``OptimizerHook``.
    """


@HOOKS.register_module()
class MTAFp16OptimizerHook(_ClipHeadsApart, Fp16OptimizerHook):
    """mmcv's ``Fp16OptimizerHook`` (loss scaling with ``torch.cuda.amp.GradScaler``) clipping the heads apart.

    mmcv's hook unscales the gradients before it clips, so each norm is taken on the true gradients.
    Without CUDA the ``GradScaler`` disables itself and the hook trains in fp32.
    """


@HOOKS.register_module()
class MTACheckpointHook(CheckpointHook):
    """mmcv's ``CheckpointHook`` that also writes the bare detector's checkpoint and saves the random streams.

    ``checkpoint_config = dict(type='MTACheckpointHook', interval=1)`` (every ``CheckpointHook`` argument
    applies). With each checkpoint ``epoch_N.pth`` / ``iter_N.pth`` of the runner (which holds the heads,
    ``mta.*``, for resuming) it writes ``bare_epoch_N.pth`` / ``bare_iter_N.pth``: ``{"meta", "state_dict"}``
    of the detector with MTA detached, exactly what a run without MTA saves, so
    ``mmcv.runner.load_checkpoint(detector_built_without_mta, path, strict=True)`` loads it (mmcv's default
    is ``strict=False``, which would hide a stray key). A detector without MTA gets no bare file: the
    runner's checkpoint is already bare.

    mmcv 1.x saves no random state, so a resumed run draws other dropout masks and other positive subsets
    (TOD3Cap's ``torch.randperm``) than the run that was not interrupted. With ``save_rng=True`` every
    rank's torch / CUDA / NumPy / Python states go into the checkpoint's ``meta`` (``mta_rng_state``, one
    per rank, gathered from all ranks), and ``runner.resume(...)`` followed by ``runner.run(...)`` puts each
    rank's own back before the first step: the resumed run continues bitwise (EpochBasedRunner; an
    IterBasedRunner restarts its data loader on resume, in mmcv itself, so there the batches differ).

    Args:
        save_rng: save the random streams in each checkpoint and restore them on resume.
        bare_prefix: the bare file's name is this prefix plus the runner checkpoint's name.
        **kwargs: mmcv's ``CheckpointHook`` arguments (``interval``, ``by_epoch``, ``max_keep_ckpts``, ...).
    """

    def __init__(self, *args: Any, save_rng: bool = True, bare_prefix: str = "bare_", **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.save_rng = save_rng
        self.bare_prefix = bare_prefix

    def before_run(self, runner: Any) -> None:
        """mmcv's setup, then the random states of a resumed run (popped from ``runner.meta``: its log is JSON)."""
        super().before_run(runner)
        states = runner.meta.pop(RNG_META_KEY, None) if isinstance(runner.meta, dict) else None
        if states is None or not self.save_rng:
            return
        rank, world_size = get_dist_info()
        if len(states) != world_size:
            warnings.warn(f"The checkpoint holds the random states of {len(states)} ranks, this run has {world_size}: "
                          "they were not restored, so the resumed run draws other random numbers than the run that "
                          "saved it", MTAWarning, stacklevel=2)
            return
        set_rng_state(states[rank])

    def _save_checkpoint(self, runner: Any) -> None:
        """Every rank: gather the random states; rank 0: mmcv's checkpoint, then the bare one."""
        if self.save_rng:
            if runner.meta is None:
                runner.meta = {}
            runner.meta[RNG_META_KEY] = _gather(rng_state())
        super()._save_checkpoint(runner)  # master_only
        self._save_bare(runner)

    @master_only
    def _save_bare(self, runner: Any) -> None:
        model = _bare_module(runner.model)
        mta = get_mta(model)
        if mta is None:
            return
        with mta.detached():
            state = weights_to_cpu(get_state_dict(model))
        epoch, iteration = runner.epoch + 1, runner.iter + (0 if self.by_epoch else 1)
        name = self.bare_prefix + self._checkpoint_name(epoch if self.by_epoch else iteration)
        payload = {"meta": {"epoch": epoch, "iter": iteration, "model": type(model).__name__, "bare": True},
                   "state_dict": state}
        self._write(self.file_client.join_path(self.out_dir, name), payload)
        if self.max_keep_ckpts > 0:
            current = epoch if self.by_epoch else iteration
            for step in range(current - self.max_keep_ckpts * self.interval, 0, -self.interval):
                old = self.file_client.join_path(self.out_dir, self.bare_prefix + self._checkpoint_name(step))
                if not self.file_client.isfile(old):
                    break
                self.file_client.remove(old)

    def _checkpoint_name(self, step: int) -> str:
        default = "epoch_{}.pth" if self.by_epoch else "iter_{}.pth"
        return self.args.get("filename_tmpl", default).format(step)

    def _write(self, path: str, payload: dict[str, Any]) -> None:
        if self.file_client.name == "HardDiskBackend":
            with atomic_open(Path(path), "wb") as handle:
                torch.save(payload, handle)
            return
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        self.file_client.put(buffer.getvalue(), path)


def _gather(state: dict[str, Any]) -> list[dict[str, Any]]:
    """Every rank's ``state``, by rank (all ranks must call it: it is a collective under DDP)."""
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return [state]
    states: list[Any] = [None] * torch.distributed.get_world_size()
    torch.distributed.all_gather_object(states, state)
    return states
