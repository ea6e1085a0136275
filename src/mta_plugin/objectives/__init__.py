"""MTA's alignment objectives, one class each, and their registry.

* :class:`~mta_plugin.objectives.base.Objective` — the interface (taps, widths, head, step inputs, loss
  term, diagnostics); :class:`StepBatch` and :class:`ObjectiveTerm` what goes in and out of a step.
* :class:`BLAObjective` (``mta.bla``) and :class:`DCAObjective` (``mta.dca``): the paper's two.
* :func:`register_objective` — add a third: a subclass with a ``name`` and a ``config_class`` (a dataclass
  with ``enabled`` and ``weight``); it is on where the run config has an enabled ``mta.<name>`` section.
"""

from mta_plugin.objectives.base import Objective, ObjectiveTerm, StepBatch, expect_rows, last_dim
from mta_plugin.objectives.bla import BLAObjective
from mta_plugin.objectives.dca import DCAObjective
from mta_plugin.objectives.registry import (
    dimension_keys,
    enabled_objectives,
    register_objective,
    registered_objectives,
    require_dimensions,
    unregister_objective,
)

__all__ = [
    "BLAObjective",
    "DCAObjective",
    "Objective",
    "ObjectiveTerm",
    "StepBatch",
    "dimension_keys",
    "require_dimensions",
    "enabled_objectives",
    "expect_rows",
    "last_dim",
    "register_objective",
    "registered_objectives",
    "unregister_objective",
]
