"""``mta-cache-text``: fill the caption-embedding cache for every caption of a dataset."""

from __future__ import annotations

from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from mta_plugin.cli import CONFIG_PATH, VERSION_BASE
from mta_plugin.cli._app import run_reported
from mta_plugin.errors import MTAConfigError


def run_cache_text(cfg: DictConfig) -> dict[str, Any]:
    from mta_plugin.cli._validate import validate_config

    validate_config(cfg, "cache_text")
    from mta_plugin.cli._common import build_datamodule, log
    from mta_plugin.text import CaptionEmbeddingCache
    from mta_plugin.text_targets import build_text_encoder

    if not cfg.mta.get("text_cache_dir"):
        raise MTAConfigError("Expected `mta.text_cache_dir` to name the cache folder, got null")
    dm = build_datamodule(cfg, "fit")
    captions: list[str] = []
    for split in cfg.splits:
        captions.extend(dm.all_captions(split))
    unique = list(dict.fromkeys(captions))
    encoder = build_text_encoder(OmegaConf.to_container(cfg.mta.text_encoder, resolve=True))
    cache = CaptionEmbeddingCache(cfg.mta.text_cache_dir, encoder)
    encoded = cache.warm(unique, batch_size=cfg.batch_size, progress=True)
    summary = {"captions": len(captions), "unique": len(unique), "newly_encoded": encoded,
               "cache": str(cache.directory), "encoder": encoder.identity}
    log.info("Caption cache: %s", summary)
    print(summary)
    return summary


@hydra.main(config_path=CONFIG_PATH, config_name="cache_text", version_base=VERSION_BASE)
def main(cfg: DictConfig) -> None:
    run_reported(cfg, "mta-cache-text", run_cache_text)


if __name__ == "__main__":
    main()
