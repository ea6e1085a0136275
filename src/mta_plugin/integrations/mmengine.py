"""MTA for mmengine stacks: ``MTAModel``, ``MTACheckpointHook``, ``MTARandomStateHook``, ``MTAOptimWrapperConstructor``.

mmengine's ``BaseModel.train_step`` runs the forward, ``parse_losses`` (the sum of every
returned key containing ``loss``) and the optimizer update in one call, and the runner
builds the optimizer wrapper and the DDP wrapper from the model before any hook runs.
So MTA cannot be added by a hook: the wrapper attaches it when it is constructed (the
heads then exist when the optimizer and DDP see the model) and adds the alignment terms
to the loss dict that its own ``forward(mode="loss")`` returns.

Importing this module registers ``MTAModel`` in ``mmengine.registry.MODELS``,
``MTACheckpointHook`` and ``MTARandomStateHook`` in ``HOOKS`` and ``MTAOptimWrapperConstructor`` in
``OPTIM_WRAPPER_CONSTRUCTORS``; in a config file (the guide: ``docs/guide_mmengine.md``)::

    custom_imports = dict(imports=["mta_plugin.integrations.mmengine"], allow_failed_imports=False)
    model = dict(
        type="MTAModel",
        model=dict(type="MyDetector", ...),        # the user's model config (or an nn.Module)
        mta=dict(bla=dict(tap=..., in_dim=768), dca=dict(cls_tap=..., box_tap=..., caption_tap=...,
                 num_classes=10, box_dim=10, caption_dim=32000)),
        targets="my_project.mta_targets:targets",  # or a callable
        text_encoder=dict(kind="minilm"),          # optional: default `mta.text_encoder`
    )
    custom_hooks = [dict(type="MTACheckpointHook"),   # bare checkpoints beside the runner's
                    dict(type="MTARandomStateHook")]  # random streams saved, so a resume with dropout is bitwise
    # with clip_grad: clip the heads apart from the model (one norm over both would let the heads set it)
    optim_wrapper = dict(constructor="MTAOptimWrapperConstructor", clip_grad=dict(max_norm=35), optimizer=...)

The ``targets`` function is called after the user's model ran in loss mode, with the taps
armed: ``targets(model, inputs, data_samples, losses)`` (``model`` is the user's model,
``losses`` its loss dict) returns the keyword arguments of :meth:`mta_plugin.core.MTA.compute`
(``captions`` or ``text_embeddings``, ``query_index``, ``caption_mask``, ``valid``).
"""

from __future__ import annotations

import importlib
import inspect
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

import torch
from torch import nn

try:
    from mmengine.dist import get_dist_info, is_main_process
    from mmengine.hooks import Hook
    from mmengine.model import BaseModel, is_model_wrapper
    from mmengine.optim import DefaultOptimWrapperConstructor, OptimWrapper
    from mmengine.registry import HOOKS, MODELS, OPTIM_WRAPPER_CONSTRUCTORS
    from mmengine.runner import IterBasedTrainLoop
except ImportError as err:  # pragma: no cover - exercised only without mmengine
    raise ModuleNotFoundError(
        "`mta_plugin.integrations.mmengine` requires mmengine. HINT: pip install \"mta-plugin[mmengine]\""
    ) from err

from mta_plugin.config import MTAConfig
from mta_plugin.core import MTA, AlignmentOutput
from mta_plugin.errors import MTAConfigError, MTAError, MTAWarning
from mta_plugin.export import inference_state_dict
from mta_plugin.integrations._rng import rng_state, set_rng_state
from mta_plugin.objectives import require_dimensions
from mta_plugin.optim import split_parameters

LOSS_PREFIX = "loss_mta"
"""Prefix of the alignment terms in the loss dict (``loss_mta_bla``, ``loss_mta_dca``): summed by ``parse_losses``."""

LOG_PREFIX = "mta_"
"""Prefix of the diagnostics in the loss dict (``mta_bla_cosine``, ...): no ``loss`` in them, logged, not summed."""

_COMPUTE_ARGS = frozenset(inspect.signature(MTA.compute).parameters) - {"self"}


@MODELS.register_module()
class MTAModel(BaseModel):
    """The user's mmengine model with MTA's taps and heads attached at construction.

    The heads live at ``model.<mta.attribute>`` of the user's model (``model.mta`` by default),
    so their parameter names in this wrapper start with ``model.mta.``: the optimizer wrapper
    (``paramwise_cfg=dict(custom_keys={"model.mta.": dict(lr_mult=...)})``), DDP and the
    runner's checkpoints all see them. ``predict`` and ``tensor`` modes are the user's
    model's own (taps not armed); a checkpoint of the bare model is
    :meth:`bare_state_dict` or :class:`MTACheckpointHook`.

    Args:
        model: the user's model: a config dict built with ``MODELS.build`` (so the runner's
            ``default_scope`` applies) or an ``nn.Module``. It is called as
            ``model(inputs, data_samples, mode=...)``.
        mta: the MTA config mapping (the keys of :class:`~mta_plugin.config.MTAConfig`). Head
            dimensions must be set (``bla.in_dim``; ``dca.num_classes``, ``dca.box_dim``,
            ``dca.caption_dim``): no probe forward runs inside a registry build. With
            ``enabled: false`` nothing is attached and the wrapper trains as the bare model.
        targets: ``targets(model, inputs, data_samples, losses) -> dict`` of
            :meth:`MTA.compute` keyword arguments, or its import path ``"package.module:function"``.
        text_encoder: the frozen text encoder (an object or a ``{kind: ...}`` mapping);
            default ``mta.text_encoder``.
        data_preprocessor: the preprocessor to run once per step; default the user's model's
            own ``data_preprocessor`` (shared, never run twice), else mmengine's default.
        init_cfg: mmengine's ``init_cfg`` of the wrapper itself (the user's model keeps its own).

    Raises:
        MTAConfigError: a head dimension is missing, ``targets`` is not a callable or an
            importable path, or ``model`` is neither a mapping nor an ``nn.Module``.
    """

    def __init__(
        self,
        model: Mapping[str, Any] | nn.Module,
        mta: Mapping[str, Any] | MTAConfig | None,
        targets: Callable[..., Mapping[str, Any]] | str,
        text_encoder: Any = None,
        data_preprocessor: Mapping[str, Any] | nn.Module | None = None,
        init_cfg: Mapping[str, Any] | None = None,
    ) -> None:
        config = MTAConfig.from_dict(mta)
        if config.active:
            require_dimensions(config, "`model.mta` of MTAModel")
        targets_fn = _resolve_callable(targets, "targets")
        user = _build_model(model)
        if data_preprocessor is None:
            data_preprocessor = getattr(user, "data_preprocessor", None)
        super().__init__(data_preprocessor=data_preprocessor, init_cfg=init_cfg)
        self.model = user
        self._targets = targets_fn
        self._mta = MTA.attach(user, config, text_encoder=text_encoder) if config.active else None

    @property
    def mta(self) -> MTA | None:
        """The attached :class:`~mta_plugin.core.MTA` controller (None when ``mta.enabled`` is false)."""
        return self._mta

    @contextmanager
    def bare(self) -> Iterator[nn.Module]:
        """The user's model without MTA's hooks and heads for the block (:meth:`MTA.detached`)."""
        with self._mta.detached() if self._mta is not None else nullcontext(self.model) as bare:
            yield bare

    def init_weights(self) -> None:
        """mmengine's weight initialisation of the user's model, with the heads out of its reach.

        The heads sit inside the user's model, so an ``init_cfg`` such as ``dict(type="Xavier",
        layer="Linear")`` (applied with ``module.apply``) would re-initialise them from the global
        RNG: their own initialisation (``mta.seed``, BLA's zero last layer) would be lost and the
        user's later random draws shifted. Detached for the call, the user's model initialises
        exactly as it does without MTA.
        """
        with self.bare():
            super().init_weights()

    def bare_state_dict(self) -> dict[str, torch.Tensor]:
        """The user's model's state_dict without MTA keys nor the wrapper's ``model.`` prefix, on the CPU.

        It loads with ``strict=True`` into the user's model built without the wrapper.
        """
        return {key: value.cpu() for key, value in inference_state_dict(self.model).items()}

    def forward(self, inputs: Any, data_samples: Any = None, mode: str = "tensor") -> Any:
        """The user's model's forward; in ``loss`` mode with the alignment terms and diagnostics added.

        Args:
            inputs: the batch inputs from the data preprocessor.
            data_samples: the batch's data samples from the data preprocessor.
            mode: ``loss``, ``predict`` or ``tensor`` (mmengine's convention).

        Returns:
            ``predict``/``tensor``: exactly the user's model's output. ``loss``: the user's loss
            dict, then ``loss_mta_bla`` / ``loss_mta_dca`` (λ·L, summed by ``parse_losses``),
            then the diagnostics as ``mta_<name>`` tensors (logged, not summed).
        """
        mta = self._mta
        if mode != "loss" or mta is None or not mta.attached:
            return self.model(inputs, data_samples, mode=mode)
        with mta.step():
            losses = self.model(inputs, data_samples, mode="loss")
            out = mta.compute(**self._step_targets(inputs, data_samples, losses))
        return self._with_alignment(losses, out)

    def _step_targets(self, inputs: Any, data_samples: Any, losses: Any) -> dict[str, Any]:
        """Call ``targets`` and check that it gave a mapping of :meth:`MTA.compute` arguments."""
        if not isinstance(losses, Mapping):
            raise MTAError(
                f"Expected `{type(self.model).__name__}(..., mode='loss')` to return a dict of losses, "
                f"got {type(losses).__name__}"
            )
        kwargs = self._targets(self.model, inputs, data_samples, losses)
        if not isinstance(kwargs, Mapping) or not set(kwargs) <= _COMPUTE_ARGS:
            got = sorted(kwargs) if isinstance(kwargs, Mapping) else type(kwargs).__name__
            raise MTAError(
                f"Expected `targets` ({_name(self._targets)}) to return a dict with keys among "
                f"{sorted(_COMPUTE_ARGS)}, got {got}"
            )
        return dict(kwargs)

    def _with_alignment(self, losses: Mapping[str, Any], out: AlignmentOutput) -> dict[str, Any]:
        """``losses`` plus the weighted alignment terms and the diagnostics (as tensors beside the loss)."""
        assert self._mta is not None
        device = out.loss.device
        extra: dict[str, Any] = dict(out.loss_dict(LOSS_PREFIX))
        for key, value in self._mta.diagnostics(out).items():
            extra[LOG_PREFIX + key] = value if isinstance(value, torch.Tensor) else torch.tensor(value, device=device)
        clash = sorted(set(extra) & set(losses))
        if clash:
            raise MTAError(
                f"Expected the loss dict of `{type(self.model).__name__}` to have no key {clash}: MTAModel adds "
                "its own terms under these names"
            )
        return {**losses, **extra}

    def get_extra_state(self) -> torch.Tensor:
        """The controller's counters as one int64 tensor, saved in the runner's checkpoints.

        A tensor, not a dict: the runner broadcasts every state_dict value in DDP
        (``Runner._init_model_weights``) and accepts only tensors there.
        """
        counters = {} if self._mta is None else self._mta.stats.state_dict()
        return torch.tensor([counters[k] for k in sorted(counters)], dtype=torch.int64)

    def set_extra_state(self, state: torch.Tensor) -> None:
        """Restore the counters written by :meth:`get_extra_state` (a checkpoint without MTA leaves them)."""
        if self._mta is None or state.numel() == 0:
            return
        keys = sorted(self._mta.stats.state_dict())
        if state.numel() != len(keys):
            raise MTAError(f"Expected {len(keys)} MTA counters {keys} in the checkpoint, got {state.numel()}")
        self._mta.stats.load_state_dict(dict(zip(keys, state.tolist())))


@HOOKS.register_module()
class MTACheckpointHook(Hook):
    """Writes a checkpoint of the bare user model whenever the runner saves one, and at the end of training.

    The file is ``{"meta": ..., "state_dict": ...}`` without any MTA key and without the
    wrapper's ``model.`` prefix: it loads with ``strict=True`` into the user's model built
    on its own (``mmengine.runner.load_checkpoint(model, path, strict=True)``; mmengine
    defaults to ``strict=False``, which would hide a stray key).

    Args:
        out_dir: folder of the files; default the runner's ``work_dir``.
        filename_tmpl: name of the file written beside each runner checkpoint, formatted
            with the checkpoint's ``iter`` (as mmengine counts it, 1-based after the step).
        final_filename: name of the file written after training (None: none).
    """

    priority = "VERY_LOW"

    def __init__(
        self,
        out_dir: str | None = None,
        filename_tmpl: str = "bare_iter_{}.pth",
        final_filename: str | None = "bare_final.pth",
    ) -> None:
        self.out_dir = out_dir
        self.filename_tmpl = filename_tmpl
        self.final_filename = final_filename

    def before_train(self, runner: Any) -> None:
        """Check, before the first step, that the runner trains an :class:`MTAModel`."""
        _mta_model(runner)

    def before_save_checkpoint(self, runner: Any, checkpoint: dict) -> None:
        """Write the bare checkpoint matching the one the runner is saving (the runner calls it on rank 0)."""
        meta = checkpoint.get("meta", {})
        epoch, iteration = meta.get("epoch", runner.epoch), meta.get("iter", runner.iter)
        self._write(runner, self.filename_tmpl.format(iteration), epoch, iteration)

    def after_train(self, runner: Any) -> None:
        """Write the final bare checkpoint (rank 0 only)."""
        if self.final_filename is not None and is_main_process():
            self._write(runner, self.final_filename, runner.epoch, runner.iter)

    def _write(self, runner: Any, filename: str, epoch: int, iteration: int) -> Path:
        from mta_plugin._fileio import atomic_open, make_dirs

        model = _mta_model(runner)
        folder = make_dirs(self.out_dir if self.out_dir is not None else runner.work_dir)
        payload = {
            "meta": {"epoch": epoch, "iter": iteration, "model": type(model.model).__name__, "bare": True},
            "state_dict": model.bare_state_dict(),
        }
        path = folder / filename
        with atomic_open(path, "wb") as handle:
            torch.save(payload, handle)
        return path


RNG_CHECKPOINT_KEY = "mta_rng_state"
"""Key of the runner's checkpoint dict that :class:`MTARandomStateHook` writes the random streams under."""


@HOOKS.register_module()
class MTARandomStateHook(Hook):
    """Saves the random streams with every checkpoint and puts them back when the run resumes.

    mmengine 0.10 saves no random state: a resumed run draws other dropout masks (and other random
    numbers anywhere in the model or the data pipeline) than the run that was not interrupted, with MTA
    or without, and ends elsewhere. With this hook in ``custom_hooks`` the checkpoint holds the torch
    (CPU and initialised CUDA), NumPy and Python states (``mta_rng_state``; plain tensors and numbers,
    so the checkpoint still loads with ``weights_only=True``), and a resume continues bitwise. Any model
    works (the bare baseline too), not only an :class:`MTAModel`.

    When they come back: before the first step of an ``IterBasedTrainLoop``, after it has skipped the
    batches already seen (that skipping opens the data loader again, which draws a seed), and at
    ``before_train`` for an ``EpochBasedTrainLoop``, before the next epoch opens its loader. Not restored:
    a ``load_from`` without ``resume`` (a new run from old weights, iteration 0); under DDP the ranks
    other than 0 (mmengine saves checkpoints on rank 0 alone, so only its streams are in the file; the
    other ranks keep their seeded streams and say so once). An iteration-based resume exactly at the
    end of a pass over the data, or with loader workers (they are seeded from the loader's draw), is
    not bitwise either.
    """

    priority = "VERY_LOW"

    def __init__(self) -> None:
        self._pending: dict[str, Any] | None = None

    def before_save_checkpoint(self, runner: Any, checkpoint: dict) -> None:
        """Add this process's random streams to the checkpoint the runner is saving."""
        checkpoint[RNG_CHECKPOINT_KEY] = rng_state()

    def after_load_checkpoint(self, runner: Any, checkpoint: dict) -> None:
        """Keep the streams of a loaded checkpoint until the resumed loop is about to draw."""
        self._pending = checkpoint.get(RNG_CHECKPOINT_KEY)

    def before_train(self, runner: Any) -> None:
        if not isinstance(runner.train_loop, IterBasedTrainLoop):
            self._restore(runner)

    def before_train_iter(self, runner: Any, batch_idx: int, data_batch: Any = None) -> None:
        self._restore(runner)

    def _restore(self, runner: Any) -> None:
        state, self._pending = self._pending, None
        if state is None or (runner.iter == 0 and runner.epoch == 0):  # nothing saved, or load_from: a new run
            return
        rank, world_size = get_dist_info()
        if rank != 0:
            warnings.warn(f"Rank {rank} of {world_size}: the checkpoint holds rank 0's random streams only "
                          "(mmengine saves on rank 0); this rank keeps its seeded streams after the resume",
                          MTAWarning, stacklevel=2)
            return
        set_rng_state(state)


@OPTIM_WRAPPER_CONSTRUCTORS.register_module()
class MTAOptimWrapperConstructor(DefaultOptimWrapperConstructor):
    """mmengine's default optimizer-wrapper constructor, whose ``clip_grad`` clips the heads apart from the model.

    ``optim_wrapper=dict(clip_grad=dict(max_norm=35))`` takes one norm over every parameter of
    the optimizer, the heads' included: their gradient would change how hard the user's model
    is clipped (the heads' gradients can be large). Built by this constructor
    (``optim_wrapper=dict(constructor="MTAOptimWrapperConstructor", clip_grad=..., ...)``), the
    wrapper clips the user's parameters first, the very list in the very order that the run
    without MTA clips (logged as ``train/grad_norm``), then the heads alone with the same
    settings (``train/mta_grad_norm``). Everything else is the default constructor's.
    """

    def __call__(self, model: nn.Module) -> OptimWrapper:
        """Build the optimizer wrapper; with an :class:`MTAModel` and ``clip_grad``, clip the heads apart."""
        wrapper = super().__call__(model)
        inner = model.module if is_model_wrapper(model) else model
        if isinstance(inner, MTAModel) and inner.mta is not None and wrapper.clip_grad_kwargs:
            heads = list(inner.mta.parameters())
            # an instance attribute shadowing OptimWrapper._clip_grad, so AmpOptimWrapper & co. keep the rest
            wrapper._clip_grad = lambda: _clip_grad_apart(wrapper, heads)  # type: ignore[method-assign]
        return wrapper


def _clip_grad_apart(wrapper: OptimWrapper, head_params: list[nn.Parameter]) -> None:
    """``OptimWrapper._clip_grad`` run on the model's parameters, then on the heads' (``head_params``) alone."""
    groups = wrapper.optimizer.param_groups
    with_grad = (p for g in groups for p in g["params"] if p.requires_grad and p.grad is not None)
    stack, heads = split_parameters(with_grad, head_params)
    for params, name in ((stack, wrapper.grad_name), (heads, f"{LOG_PREFIX}{wrapper.grad_name}")):
        if params:
            norm = wrapper.clip_func(params, **wrapper.clip_grad_kwargs)
            if norm is not None:  # clip_grad_value_ returns None
                wrapper.message_hub.update_scalar(f"train/{name}", float(norm))


def _mta_model(runner: Any) -> MTAModel:
    model = runner.model.module if is_model_wrapper(runner.model) else runner.model
    if not isinstance(model, MTAModel):
        raise MTAConfigError(
            f"Expected the runner's model to be an `MTAModel` for MTACheckpointHook, got {type(model).__name__}. "
            "HINT: model = dict(type='MTAModel', model=<your model config>, mta=..., targets=...)"
        )
    return model


def _resolve_callable(value: Any, what: str) -> Callable[..., Any]:
    """``value`` if callable, else the object named by ``"package.module:attribute"``."""
    if callable(value):
        return value
    if not isinstance(value, str) or value.count(":") != 1:
        raise MTAConfigError(
            f"Expected `{what}` to be a callable or an import path 'package.module:function', got {value!r}"
        )
    module_name, _, attribute = value.partition(":")
    try:
        found: Any = importlib.import_module(module_name)
        for part in attribute.split("."):
            found = getattr(found, part)
    except (ImportError, AttributeError) as err:
        raise MTAConfigError(f"Expected `{what}` {value!r} to name an importable callable: {err}") from None
    if not callable(found):
        raise MTAConfigError(f"Expected `{what}` {value!r} to be callable, got {type(found).__name__}")
    return found


def _build_model(model: Any) -> nn.Module:
    if isinstance(model, nn.Module):
        return model
    if isinstance(model, Mapping):
        return MODELS.build(model)
    raise MTAConfigError(f"Expected `model` to be a config dict or an nn.Module, got {type(model).__name__}")


def _name(fn: Callable[..., Any]) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"
