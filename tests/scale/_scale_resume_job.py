"""One toy training run with MTA, as its own process: ``python _scale_resume_job.py OUT MODE [CKPT]``.

``MODE`` is ``straight`` (two epochs, uninterrupted), ``killed`` (checkpoint every 3 steps, then
SIGKILL itself right after step 5, mid-epoch) or ``resume`` (continue from ``CKPT`` to the end of the
two epochs). Every run writes ``OUT/<MODE>/losses.jsonl`` (one line per step, flushed, so a killed run
keeps what it did) and ``OUT/<MODE>/encoded.txt`` (the captions the text encoder was asked to encode);
runs that finish also write ``OUT/<MODE>/final.pt`` (state dict, MTA stats, loader state). The killed
and the resumed run share the caption-embedding cache ``OUT/text_cache``; the straight run has its own.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import lightning.pytorch as pl
import torch
from _scale_helpers import ResumableLoader, ToyLit, ToyScenes, toy_mta_config
from lightning.pytorch.callbacks import ModelCheckpoint

from mta_plugin import MTACallback
from mta_plugin.core import get_mta
from mta_plugin.text import HashingTextEncoder

KILL_AFTER_STEP, CHECKPOINT_EVERY, EPOCHS = 5, 3, 2


class LoggingEncoder(HashingTextEncoder):
    """The hashing encoder, writing every caption it is asked to encode to a file."""

    def __init__(self, log: Path) -> None:
        super().__init__(dim=12)
        self.log = log

    def encode(self, captions):
        with open(self.log, "a") as f:
            f.writelines(c + "\n" for c in captions)
        return super().encode(captions)


class Recorder(pl.Callback):
    """Writes each step's losses; kills the process when told to."""

    def __init__(self, path: Path, kill_after: int | None) -> None:
        self.path, self.kill_after = path, kill_after

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        record = {**pl_module.history[-1], "global_step": trainer.global_step, "epoch": trainer.current_epoch}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        if self.kill_after is not None and trainer.global_step == self.kill_after:
            os.kill(os.getpid(), signal.SIGKILL)  # a real kill: no teardown, no final checkpoint


def main(out: Path, mode: str, ckpt: str | None) -> None:
    torch.set_num_threads(1)
    run = out / mode
    run.mkdir(parents=True, exist_ok=True)
    pl.seed_everything(0, workers=True)
    model = ToyLit(lr=0.02, optimizer="adamw")
    loader = ResumableLoader(ToyScenes(16, seed=1, empty=[5]), batch_size=2, seed=3)
    cache = out / ("text_cache_straight" if mode == "straight" else "text_cache")  # killed + resume share one
    config = toy_mta_config(text_cache_dir=str(cache))
    mta_cb = MTACallback(config, text_encoder=LoggingEncoder(run / "encoded.txt"))
    callbacks: list[pl.Callback] = [Recorder(run / "losses.jsonl", KILL_AFTER_STEP if mode == "killed" else None),
                                    mta_cb]
    if mode == "killed":
        callbacks.append(ModelCheckpoint(dirpath=run / "ckpt", filename="{step}", every_n_train_steps=CHECKPOINT_EVERY,
                                         save_top_k=-1))
    trainer = pl.Trainer(max_epochs=EPOCHS, accelerator="cpu", devices=1, deterministic=True, logger=False,
                         enable_checkpointing=mode == "killed", enable_progress_bar=False, enable_model_summary=False,
                         callbacks=callbacks)
    trainer.fit(model, loader, ckpt_path=ckpt)
    torch.save({"state_dict": model.state_dict(), "stats": get_mta(model).state_dict(),
                "global_step": trainer.global_step, "loader": loader.state_dict()}, run / "final.pt")


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else None)
