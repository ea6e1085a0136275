"""``mta-train``: train with MTA, evaluate, export, write ``results.json`` and BEV pictures.

``mta-train ckpt_path=<run>/checkpoints/last.ckpt`` resumes a run (Lightning's ``ckpt_path``): global step,
optimizer and scheduler state, MTA heads, counters and text-cache handle come from the checkpoint; the resumed
run writes into a new run folder.

A re-run of the same multirun (``mta-train -m ... hydra.sweep.dir=X``) skips the runs that completed with the same
config and redoes the unfinished ones in fresh folders (the old ones moved aside, never deleted); a completed run
whose config differs is an error naming the keys. ``skip_completed=false`` redoes every run. See
:mod:`mta_plugin.cli._resume` and docs/evaluating_mta.md, "Resuming a sweep".
"""

from __future__ import annotations

from typing import Any

import hydra
from omegaconf import DictConfig

from mta_plugin.cli import CONFIG_PATH, VERSION_BASE
from mta_plugin.cli._fit import fit_run
from mta_plugin.cli._fit import set_gt_box_evaluation as _set_gt_box_evaluation  # noqa: F401 (its old name)
from mta_plugin.cli._resume import run_resumable


def run_train(cfg: DictConfig) -> dict[str, Any]:
    """Everything ``mta-train`` does, callable from Python with a composed config."""
    from mta_plugin.cli._validate import validate_config

    validate_config(cfg, "train")  # before any file is written or any data generated
    from mta_plugin.reference.stages import prepare_stages

    cfg = prepare_stages(cfg)  # stage 0 / stage 1 (experiment=paper_regime): built once, then reused
    return fit_run(cfg)


@hydra.main(config_path=CONFIG_PATH, config_name="train", version_base=VERSION_BASE)
def main(cfg: DictConfig) -> None:
    run_resumable(cfg, "mta-train", run_train)  # a multirun re-run skips the runs that completed (cli._resume)

if __name__ == "__main__":
    main()
