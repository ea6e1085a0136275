"""Re-exports :class:`~mta_plugin.text.targets.TextTargets` and ``build_text_encoder`` for ``core.py`` alone.

Nothing else imports this module; it goes when ``core.py`` imports :mod:`mta_plugin.text` directly.
"""

from __future__ import annotations

from mta_plugin.text.factory import build_text_encoder
from mta_plugin.text.targets import TextTargets

__all__ = ["TextTargets", "build_text_encoder"]
