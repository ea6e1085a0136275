"""A third alignment objective in a module of your own: its own step input, counter and output field.

``gtrows`` penalises ``||W f||²`` of a tapped feature ``f`` (one row per captioned object, e.g. the reference
stack's box token ``stack.caption_head.box_proj``) through a head ``W`` of its own. It reads the step input
``gt_index`` (which GT object each row is, -1 for padding: the reference stack offers it to every objective that
declares it, through ``MTAMixin.mta_step_inputs``), counts the aligned rows that have a GT object in its counter
``gtrows_rows`` (saved in checkpoints with MTA's) and reports this step's count as its output field
``gtrows_kept`` (``out.gtrows_kept``, logged as ``train/mta/gtrows_kept``). Train it with the reference app::

    PYTHONPATH=examples mta-train 'imports=[third_objective]' +mta.gtrows.tap=stack.caption_head.box_proj

(``imports`` runs this module, which registers the objective, before the config is checked; its section is
``mta.gtrows``). Nothing in the plugin names it: ``tests/cli/test_third_objective.py`` trains it so.
"""
from dataclasses import dataclass
from typing import Any

from torch import nn

from mta_plugin.objectives import Objective, ObjectiveTerm, last_dim, register_objective
from mta_plugin.taps import TapSpec


@dataclass
class GTRowsConfig:
    enabled: bool = True
    weight: float = 0.1
    tap: Any = None
    in_dim: int | None = None


@register_objective
class GTRowsObjective(Objective):
    name = "gtrows"
    config_class = GTRowsConfig
    dimensions = {"gtrows_in": "in_dim"}
    step_inputs = ("gt_index",)
    counter_names = ("gtrows_rows",)

    def tap_specs(self):
        return {"gtrows": TapSpec.coerce(self.config.tap, "mta.gtrows.tap")}

    def probe_dimensions(self):
        return {"gtrows_in": last_dim(self.mta.taps["gtrows"].get(), "gtrows", 2)}

    def build_head(self, dims):
        return nn.Linear(dims["gtrows_in"], 2)

    def rows(self):
        return self.tap_rows("gtrows")

    def compute(self, batch):
        gt_index = batch.inputs["gt_index"].to(batch.keep.device)
        kept = int((batch.keep & (gt_index >= 0)).sum())
        self.counters["gtrows_rows"] += kept
        features = self.tapped("gtrows")[batch.keep]
        loss = self.head(features).pow(2).sum(-1).mean() if len(features) else self.head.weight.sum() * 0.0
        return ObjectiveTerm(loss, {"gtrows_norm": features.detach().norm(dim=-1).mean()}, {"gtrows_kept": kept})

    def diagnostics(self, out):
        return {"gtrows_kept": float(out.gtrows_kept)}
