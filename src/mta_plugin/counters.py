"""MTA's running counts: the controller's own and each objective's, saved in checkpoints as one flat dict."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from mta_plugin.errors import MTAError


@dataclass
class MTACounters:
    """What MTA counted so far in a run; :meth:`state_dict` is the dict every checkpoint holds.

    Attributes:
        steps: :meth:`~mta_plugin.core.MTA.compute` calls.
        skipped_nonfinite: steps whose alignment loss was non-finite and skipped (``mta.on_nonfinite: skip``).
        empty_steps: steps with no captioned object left to align.
        excluded_captions: rows left out because their caption is one of ``mta.exclude_captions``.
        objectives: each enabled objective's own counters by objective name (the very dicts the objectives
            count in, :attr:`~mta_plugin.objectives.Objective.counters`); a counter reads as an attribute too
            (``stats.dca_empty_rows``).

    Example:
        >>> counters = MTACounters(steps=3, objectives={"dca": {"dca_empty_rows": 2}})
        >>> counters["steps"], counters.dca_empty_rows, counters.state_dict()["empty_steps"]
        (3, 2, 0)
        >>> again = MTACounters(objectives={"dca": {"dca_empty_rows": 0}})
        >>> again.load_state_dict(counters.state_dict()); again == counters
        True
    """

    steps: int = 0
    skipped_nonfinite: int = 0
    empty_steps: int = 0
    excluded_captions: int = 0
    objectives: dict[str, dict[str, int]] = field(default_factory=dict)

    def __getattr__(self, name: str) -> int:
        """An objective's counter by its name (``stats.dca_empty_rows``)."""
        for own in self.__dict__.get("objectives", {}).values():
            if name in own:
                return own[name]
        raise AttributeError(f"`MTACounters` has no counter `{name}`")

    def __getitem__(self, name: str) -> int:
        """A counter by name (``counters["steps"]``), as it appears in :meth:`state_dict`."""
        state = self.state_dict()
        if name not in state:
            raise KeyError(name)
        return state[name]

    def names(self) -> tuple[str, ...]:
        """Every counter's name: the controller's, then each objective's."""
        return tuple(self.state_dict())

    def state_dict(self) -> dict[str, int]:
        own = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "objectives"}
        for counts in self.objectives.values():
            own.update(counts)
        return own

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Set the counters ``state`` names (a counter it leaves out keeps its value).

        A name this run does not count raises, unless its value is 0 (the counter of an objective that is off
        in this run, written by a run where it was on, has nothing to restore).
        """
        known = set(self.names())
        unknown = sorted(k for k, v in state.items() if k not in known and int(v) != 0)
        if unknown:
            raise MTAError(
                f"Unknown MTA counter(s) {unknown} in the saved state; expected some of {list(self.names())}"
            )
        owners = {name: counts for counts in self.objectives.values() for name in counts}
        for name, value in state.items():
            if name in owners:
                owners[name][name] = int(value)
            elif name in known:
                setattr(self, name, int(value))
