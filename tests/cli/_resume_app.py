"""A tiny Hydra app run through ``run_resumable`` as ``mta-train`` is: a sweep in seconds, no training.

``seed`` names the run folder (``hydra.sweep.subdir``); ``value`` is its only result; the environment variable
``RESUME_APP_FAIL_SEED`` makes that seed's run raise (a failed run, with the same config); each run records the
process that computed it (``pid``).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from mta_plugin.cli._resume import run_resumable

ConfigStore.instance().store(name="resume_app", node={
    "seed": 0, "value": 1, "skip_completed": True,
    "paths": {"output_dir": "${hydra:runtime.output_dir}"},
    "hydra": {"sweep": {"subdir": "seed=${seed}"}, "job": {"chdir": False}},
})


def _run(cfg: DictConfig) -> dict:
    out = Path(cfg.paths.output_dir)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    logging.getLogger("mta_plugin").info("running seed %s", cfg.seed)
    if str(cfg.seed) == os.environ.get("RESUME_APP_FAIL_SEED"):
        raise RuntimeError(f"seed {cfg.seed} fails on purpose")
    results = {"seed": cfg.seed, "value": cfg.value, "pid": os.getpid()}
    (out / "results.json").write_text(json.dumps(results))
    return results


@hydra.main(config_path=None, config_name="resume_app", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_resumable(cfg, "resume-app", _run)


if __name__ == "__main__":
    main()
