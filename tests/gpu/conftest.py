"""The GPU tests import the GPU check's functions from ``benchmarks/gpu_check.py`` (not in the wheel)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.append(str(Path(__file__).resolve().parents[2] / "benchmarks"))
