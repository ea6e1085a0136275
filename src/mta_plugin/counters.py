"""MTA's running counts: one object, saved in checkpoints as one dict."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

from mta_plugin.errors import MTAError


@dataclass
class MTACounters:
    """What MTA counted so far in a run; :meth:`state_dict` is the dict every checkpoint holds.

    Attributes:
        steps: :meth:`~mta_plugin.core.MTA.compute` calls.
        skipped_nonfinite: steps whose alignment loss was non-finite and skipped (``mta.on_nonfinite: skip``).
        empty_steps: steps with no captioned object left to align.
        dca_empty_rows: captioned rows left out of DCA because their ``caption_mask`` row was all False.
        dca_skipped_steps: steps whose kept rows were all empty for DCA (DCA's loss is then a connected zero).
        excluded_captions: rows left out because their caption is one of ``mta.exclude_captions``.

    Example:
        >>> counters = MTACounters(steps=3)
        >>> counters["steps"], counters.state_dict()["empty_steps"]
        (3, 0)
        >>> again = MTACounters(); again.load_state_dict(counters.state_dict()); again == counters
        True
    """

    steps: int = 0
    skipped_nonfinite: int = 0
    empty_steps: int = 0
    dca_empty_rows: int = 0
    dca_skipped_steps: int = 0
    excluded_captions: int = 0

    def __getitem__(self, name: str) -> int:
        """A counter by name (``counters["steps"]``), as it appears in :meth:`state_dict`."""
        if name not in self.names():
            raise KeyError(name)
        return getattr(self, name)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def state_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Set the counters ``state`` names (a counter it leaves out keeps its value); an unknown name raises."""
        unknown = sorted(set(state) - set(self.names()))
        if unknown:
            raise MTAError(
                f"Unknown MTA counter(s) {unknown} in the saved state; expected some of {list(self.names())}"
            )
        for name, value in state.items():
            setattr(self, name, int(value))
