"""A callback that SIGKILLs its own process at a given global step (a real kill: no cleanup, no finally)."""

from __future__ import annotations

import os
import signal

import lightning.pytorch as pl


class KillAtStep(pl.Callback):
    """Send SIGKILL to this process once ``trainer.global_step`` reaches ``step``."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer: pl.Trainer, *args: object) -> None:
        if trainer.global_step >= self.step:
            os.kill(os.getpid(), signal.SIGKILL)


class Interrupted(RuntimeError):
    """What :class:`RaiseAtStep` raises: the run stops there, as a crash would stop it."""


class RaiseAtStep(pl.Callback):
    """Raise :class:`Interrupted` once ``trainer.global_step`` reaches ``step`` (an in-process stand-in for a kill:
    the checkpoints written so far are all the run leaves)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer: pl.Trainer, *args: object) -> None:
        if trainer.global_step >= self.step:
            raise Interrupted(f"interrupted at global step {trainer.global_step}")
