"""``MTACallback``: attaches MTA in ``setup`` and arms the taps for every training batch."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from typing_extensions import override

from mta_plugin.config import MTAConfig
from mta_plugin.core import MTA, get_mta
from mta_plugin.errors import MTAConfigError, MTAError, MTAWarning
from mta_plugin.export import inference_state_dict
from mta_plugin.monitor import GradientMonitor


class MTACallback(pl.Callback):
    """Attach the BLA/DCA heads to a LightningModule and run their taps.

    * ``setup`` (every stage, before ``configure_optimizers`` and DDP/FSDP
      wrapping): resolve the taps, build the heads on ``pl_module.<mta.attribute>``,
      register the hooks. Idempotent: a second ``setup`` re-uses the controller.
    * ``on_fit_start``: check that the optimizers hold every head parameter.
    * ``on_train_batch_start`` / ``on_train_batch_end``: arm / clear the taps.
    * with ``mta.monitor.every_n_steps > 0``: ``on_before_backward`` (graph intact) takes the gradient of
      λ1·L_BLA and λ2·L_DCA, ``on_before_optimizer_step`` (after backward, before clipping) logs the
      per-group norms and cosine as ``<log_prefix>/monitor/<group>/<stat>`` (see :mod:`mta_plugin.monitor`);
      the history is ``callback.monitor.history``.
    * ``on_train_end``: optionally write an inference checkpoint without MTA keys.

    Args:
        config: the ``mta`` config (mapping or :class:`~mta_plugin.config.MTAConfig`).
        text_encoder: a frozen text encoder object overriding ``config.text_encoder``.
        inference_checkpoint: path of a checkpoint of the bare model written at the end of fit.
        warm_captions: captions (or a callable returning them, e.g. ``lambda: dm.all_captions("train")``)
            to encode into ``mta.text_cache_dir`` once at ``setup``, on global rank 0 while the other
            ranks wait, in a canonical order (see :meth:`~mta_plugin.text.targets.TextTargets.warm`).
            Ignored without a cache directory.
        warm_captions_from_datamodule: warm the cache with the training captions of the trainer's
            datamodule instead, ``trainer.datamodule.all_captions("train")`` (``mta-train`` sets it from
            ``warm_text_cache``). A datamodule without ``all_captions`` warms nothing (logged). Give it or
            ``warm_captions``, not both.

    Example:
        >>> cb = MTACallback({"enabled": False})
        >>> cb.config.active
        False
    """

    def __init__(
        self,
        config: MTAConfig | Mapping[str, Any] | None = None,
        text_encoder: Any = None,
        inference_checkpoint: str | os.PathLike | None = None,
        warm_captions: Sequence[str] | Callable[[], Sequence[str]] | None = None,
        warm_captions_from_datamodule: bool = False,
    ) -> None:
        if warm_captions is not None and warm_captions_from_datamodule:
            raise MTAConfigError(
                "Expected one source of captions to warm the text cache, got both `warm_captions` and "
                "`warm_captions_from_datamodule=True`. HINT: drop one of them"
            )
        self.config = MTAConfig.from_dict(config)
        self.text_encoder = text_encoder
        self.warm_captions = warm_captions
        self.warm_captions_from_datamodule = bool(warm_captions_from_datamodule)
        self.inference_checkpoint = inference_checkpoint
        self._pending_state: dict[str, int] = {}  # the checkpoint's counters until the controller exists
        self._pending_text: dict[str, Any] | None = None
        self._mta: MTA | None = None
        self.monitor: GradientMonitor | None = None

    @property
    def state_key(self) -> str:
        return "MTACallback"

    @override
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if not self.config.active:
            rank_zero_info("MTA is disabled: no hooks, no heads (baseline run).")
            return
        arguments = {} if self.text_encoder is None else {"text_encoder": self.text_encoder}  # BLA's
        existing = get_mta(pl_module)
        if existing is not None:  # a later stage, or attached by hand: the same config, or an error naming keys
            self._mta = MTA.attach(pl_module, self.config, **arguments)
            self._setup_monitor(trainer)
            return
        self._mta = MTA.attach(pl_module, self.config, probe=_probe_for(pl_module), **arguments)
        self._setup_monitor(trainer)
        self._mta.stats.load_state_dict(self._pending_state)
        self._check_text_handle()
        self._warm_text_cache(trainer)
        heads = sum(p.numel() for p in self._mta.heads.parameters())
        rank_zero_info(f"MTA attached: taps {self._mta.taps.describe()}; {heads:,} head parameters.")

    @override
    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self._mta is None:
            return
        in_optimizer = {id(p) for opt in trainer.optimizers for g in opt.param_groups for p in g["params"]}
        missing = [n for n, p in self._mta.heads.named_parameters() if p.requires_grad and id(p) not in in_optimizer]
        if trainer.optimizers and missing:
            raise MTAError(
                f"Expected the optimizer to train the MTA heads, but {len(missing)} head parameter(s) are in no "
                f"param group (e.g. `{missing[0]}`). HINT: build the optimizer from `self.parameters()` inside "
                "`configure_optimizers` (it runs after MTA attaches), or use `self.mta_optimizer_param_groups(lr)`."
            )

    @override
    def on_train_batch_start(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        if self._mta is not None:
            self._mta.begin_step()

    @override
    def on_train_batch_end(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if self._mta is not None:
            self._mta.end_step()

    @override
    def on_before_backward(self, trainer: pl.Trainer, pl_module: pl.LightningModule, loss: torch.Tensor) -> None:
        if self.monitor is not None and pl_module.training:
            # Lightning divides the training_step loss by accumulate_grad_batches before this hook
            self.monitor.before_backward(trainer.global_step, scale=1.0 / trainer.accumulate_grad_batches)

    @override
    def on_before_optimizer_step(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, optimizer: torch.optim.Optimizer
    ) -> None:
        if self.monitor is None:
            return
        record = self.monitor.after_backward(trainer.global_step, optimizer)
        if record is None:
            return
        prefix = f"{self.config.log_prefix}/monitor"
        values = {f"{prefix}/{k}": v for k, v in record.items() if k != "step"}
        connector = getattr(trainer, "_logger_connector", None)
        if connector is None or connector.should_update_logs:
            pl_module.log_dict(values, on_step=True, on_epoch=False, batch_size=1, sync_dist=False)
        else:
            # Lightning writes step metrics only every `log_every_n_steps` (on steps g with (g + 1) % n == 0):
            # monitored steps 0, k, 2k, ... would never reach the logger with k a multiple of n; write them now
            for logger in trainer.loggers:
                logger.log_metrics(values, step=trainer.global_step)

    def _setup_monitor(self, trainer: pl.Trainer) -> None:
        if self._mta is None or self.config.monitor.every_n_steps <= 0 or self.monitor is not None:
            return
        if trainer.world_size > 1:
            rank_zero_warn(
                "`mta.monitor` is single-process only (under DDP `.grad` is averaged across ranks, the MTA terms' "
                "gradients are not): the gradient monitor is off for this run.",
                category=MTAWarning,
            )
            return
        self.monitor = GradientMonitor.from_controller(self._mta)

    @override
    def on_exception(self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException) -> None:
        if self._mta is not None:
            self._mta.end_step()

    @override
    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.inference_checkpoint is not None and trainer.is_global_zero:
            save_inference_checkpoint(pl_module, self.inference_checkpoint)

    @override
    def state_dict(self) -> dict[str, Any]:
        counters = self._mta.stats.state_dict() if self._mta is not None else dict(self._pending_state)
        state: dict[str, Any] = {"stats": counters}
        text = self._text_handle()
        if text is not None:
            state["text"] = text
        elif self._pending_text is not None:
            state["text"] = dict(self._pending_text)
        return state

    @override
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._pending_state = {k: int(v) for k, v in state_dict.get("stats", {}).items()}
        self._pending_text = state_dict.get("text")
        if self._mta is not None:
            self._mta.stats.load_state_dict(self._pending_state)
            self._check_text_handle()

    def _text_handle(self) -> dict[str, Any] | None:
        """Which text encoder (identity, dim) and cache directory made the BLA targets of this run."""
        text = self._mta.text if self._mta is not None else None
        if text is None:
            return None
        identity = getattr(text.encoder, "identity", None)
        return {"identity": None if identity is None else str(identity), "dim": text.dim,
                "cache_dir": self.config.text_cache_dir}

    def _warm_text_cache(self, trainer: pl.Trainer) -> None:
        if self._mta is None or self._mta.text is None:
            return
        source = self._datamodule_captions(trainer) if self.warm_captions_from_datamodule else self.warm_captions
        if source is None:
            return
        if trainer.is_global_zero:
            captions = source() if callable(source) else source
            encoded = self._mta.text.warm(list(captions), progress=True)
            if encoded:
                rank_zero_info(f"MTA text cache: encoded {encoded:,} new captions before training.")
        trainer.strategy.barrier("mta_warm_text_cache")

    @staticmethod
    def _datamodule_captions(trainer: pl.Trainer) -> Callable[[], Sequence[str]] | None:
        datamodule = getattr(trainer, "datamodule", None)
        if not callable(getattr(datamodule, "all_captions", None)):
            rank_zero_info("MTA text cache: the trainer's datamodule cannot list its captions "
                           "(no `all_captions`): nothing warmed before training.")
            return None
        return lambda: datamodule.all_captions("train")

    def _check_text_handle(self) -> None:
        saved, now = self._pending_text, self._text_handle()
        if not saved or now is None:
            return
        changed = [k for k in ("identity", "dim") if saved.get(k) is not None and saved.get(k) != now[k]]
        if changed:
            rank_zero_warn(
                f"Resuming with another BLA text encoder than the checkpoint's ({', '.join(changed)}: "
                f"{[saved.get(k) for k in changed]} in the checkpoint, {[now[k] for k in changed]} now): the BLA "
                "targets change mid-run. HINT: resume with the checkpoint's `mta.text_encoder`.",
                category=MTAWarning,
            )


def _probe_for(pl_module: pl.LightningModule) -> Any:
    probe = getattr(pl_module, "mta_probe_forward", None)
    if callable(probe):
        return probe
    example = getattr(pl_module, "example_input_array", None)
    if example is None:
        return None

    def run_example() -> Any:
        if isinstance(example, Mapping):
            return pl_module(**example)
        if isinstance(example, tuple):
            return pl_module(*example)
        return pl_module(example)

    return run_example


def save_inference_checkpoint(pl_module: torch.nn.Module, path: str | os.PathLike) -> Path:
    """Write ``{"state_dict": bare state_dict, "hyper_parameters": ...}`` atomically; no MTA key inside."""
    from mta_plugin._fileio import atomic_open

    path = Path(path)
    payload = {"state_dict": inference_state_dict(pl_module)}
    hparams = getattr(pl_module, "hparams", None)
    if hparams:
        payload["hyper_parameters"] = dict(hparams)
    with atomic_open(path, "wb") as handle:
        torch.save(payload, handle)
    return path
