"""The benchmarks' tests import ``benchmarks/`` modules (``_ledger``, ``bench_mta_flops``, ``gpu_check``; not in
the wheel)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.append(str(Path(__file__).resolve().parents[2] / "benchmarks"))
