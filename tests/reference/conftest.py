"""Fixtures of the reference-stack tests."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

# benchmarks/_reference.py (the reference implementations run on this package's inputs) is shared with the
# benchmarks and stays out of the wheel: importable here as `_reference`.
sys.path.append(str(Path(__file__).resolve().parents[2] / "benchmarks"))


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
