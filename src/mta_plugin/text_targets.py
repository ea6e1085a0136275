"""Former home of :class:`TextTargets`, kept importable: it now lives in :mod:`mta_plugin.text.targets`."""

from __future__ import annotations

from mta_plugin.text.factory import build_text_encoder
from mta_plugin.text.targets import TextTargets

__all__ = ["TextTargets", "build_text_encoder"]
