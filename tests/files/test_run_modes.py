"""What a whole ``mta-train`` run writes follows the umask, so a team can share data, runs and caches.

Before _fileio every file was ``0o600`` and every folder ``0o700`` whatever the umask
(``mkstemp`` / ``mkdtemp``), and a teammate got "Permission denied" on a shared cache.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from omegaconf import open_dict

from mta_plugin.cli.train import run_train

TINY = [
    "data.generate_if_missing.num_scenes=3",
    "data.generate_if_missing.samples_per_scene=2",
    "data.image_size=[96,54]",
    "trainer.max_epochs=1",
    "+trainer.limit_train_batches=2",
    "+trainer.limit_val_batches=1",
    "evaluate.bev_samples=1",
    "mta.text_encoder.kind=hashing",
    "+mta.text_encoder.dim=32",
    "export.onnx=true",
]

# One of each kind of file a run writes; every one must exist and carry the umask's mode.
EXPECTED = [
    "data/v1.0-trainval/sample.json",       # synthetic dataset tables (staged folder, renamed)
    "data/samples",                          # ... and its images
    "run/results.json",
    "run/config.yaml",
    "run/checkpoints/last.ckpt",             # Lightning's own checkpoint
    "run/checkpoints/inference.ckpt",
    "run/export/model.pt2",
    "run/export/model.onnx",
    "run/bev/bev_00.png",
    "run/plots/pr_curves.png",
    "run/tokenizer/tokenizer.json",
    "cache",                                 # caption-cache namespace, shards and index
]


def _compose(root: Path):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("train", overrides=TINY + [f"mta.text_cache_dir={root / 'cache'}"])
    with open_dict(cfg):
        cfg.paths.output_dir = str(root / "run")
        cfg.data.data_root = str(root / "data")
    return cfg


@pytest.mark.parametrize("umask", [0o022, 0o002], ids=["umask022", "umask002"])
def test_everything_a_run_writes_follows_the_umask(tmp_path, umask):
    # Lightning saves its checkpoints through an fsspec transaction, which chmods the moved file with a
    # umask that fsspec reads once per process (an lru_cache): forget it, since this test changes the umask.
    from fsspec.implementations import local as fsspec_local

    root = tmp_path / "shared"
    old = os.umask(umask)
    fsspec_local.get_umask.cache_clear()
    try:
        root.mkdir()
        results = run_train(_compose(root))
    finally:
        os.umask(old)
        fsspec_local.get_umask.cache_clear()
    assert "onnx_error" not in results["export"], results["export"].get("onnx_error")
    for rel in EXPECTED:
        assert (root / rel).exists(), rel
    shards = list((root / "cache").rglob("*.safetensors")) + list((root / "cache").rglob("shards/*.json"))
    assert len(shards) >= 2, "the caption cache wrote no shard and index"
    wrong = []
    for path in [root, *root.rglob("*")]:
        want = (0o777 if path.is_dir() else 0o666) & ~umask
        if stat.S_IMODE(path.stat().st_mode) != want:
            wrong.append(f"{path.relative_to(tmp_path)}: {oct(stat.S_IMODE(path.stat().st_mode))} != {oct(want)}")
    assert not wrong, "\n".join(wrong[:20])
    temporaries = [p for p in root.rglob(".tmp-*")]
    assert not temporaries, temporaries
