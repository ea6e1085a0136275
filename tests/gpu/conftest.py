"""The GPU tests import the GPU check's functions from ``benchmarks/gpu_check.py`` (not in the wheel)."""

from __future__ import annotations


