"""``mta-cache-text``: fill the caption-embedding cache for every caption of a dataset.

The cache flushes a shard every ``chunk_size`` captions, so a run that is killed loses at
most one chunk and the same command run again encodes only what is still missing. The
cache encodes in its own canonical way (sorted, each caption alone unless the encoder is
batch-invariant), so the embeddings equal those ``mta-train``'s warm-up or a training step
would compute: a cache filled here gives bitwise-equal BLA targets.
"""

from __future__ import annotations

from typing import Any

import hydra
from omegaconf import DictConfig

from mta_plugin._fileio import to_plain
from mta_plugin.cli import CONFIG_PATH, VERSION_BASE
from mta_plugin.cli._app import run_reported
from mta_plugin.errors import MTAConfigError


def run_cache_text(cfg: DictConfig) -> dict[str, Any]:
    """Everything ``mta-cache-text`` does, callable from Python with a composed config.

    Returns:
        A summary: ``captions`` (all occurrences), ``unique``, ``newly_encoded``,
        ``cache`` (the namespace folder) and ``encoder`` (its identity).
    """
    from mta_plugin.cli._validate import validate_config

    validate_config(cfg, "cache_text")
    from mta_plugin.cli._common import build_datamodule, log
    from mta_plugin.text import CaptionEmbeddingCache, build_text_encoder

    if not cfg.mta.get("text_cache_dir"):
        raise MTAConfigError("Expected `mta.text_cache_dir` to name the cache folder, got null")
    dm = build_datamodule(cfg, "fit")
    captions: list[str] = []
    for split in cfg.splits:
        captions.extend(dm.all_captions(split))
    unique = sorted(set(captions))
    encoder = build_text_encoder(to_plain(cfg.mta.text_encoder))
    cache = CaptionEmbeddingCache(cfg.mta.text_cache_dir, encoder, chunk_size=int(cfg.chunk_size),
                                  exact=bool(cfg.get("exact", True)))
    encoded = cache.warm(unique, batch_size=cfg.batch_size, progress=bool(cfg.get("progress", True)))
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
