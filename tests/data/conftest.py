"""Shared tiny synthetic datasets for the data tests (a few scenes, 64x36 images)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from mta_plugin.data.synthetic import generate_synthetic_dataset

TINY = {
    "num_scenes": 4,
    "samples_per_scene": 3,
    "image_size": (64, 36),
    "seed": 7,
    "rain_fraction": 0.5,
    "night_fraction": 0.25,
    "val_fraction": 0.25,
    "missing_caption_fraction": 0.1,
}


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory):
    """A tiny dataset written once per session; tests must not modify it (copy it instead)."""
    return generate_synthetic_dataset(tmp_path_factory.mktemp("tiny") / "nuscenes", **TINY)


@pytest.fixture
def tiny_copy(tiny_dataset, tmp_path: Path) -> Path:
    """A private copy of the tiny dataset that a test may break."""
    target = tmp_path / "copy"
    shutil.copytree(tiny_dataset.root, target)
    return target
