"""A third alignment objective is one added class and a config section: no change to the controller.

The toy objective here, ``l2``, penalises ``||W f||²`` of a tapped feature ``f`` (the caption head's box
embedding, one row per captioned object) through a tiny head ``W`` of its own.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger
from omegaconf import OmegaConf
from torch import nn

from mta_plugin import MTA, MTACallback, MTAMixin
from mta_plugin.config import MTAConfig
from mta_plugin.core import get_mta
from mta_plugin.errors import MTAConfigError
from mta_plugin.objectives import (
    Objective,
    ObjectiveTerm,
    StepBatch,
    last_dim,
    register_objective,
    registered_objectives,
    unregister_objective,
)
from mta_plugin.taps import TapSpec
from mta_plugin.text import HashingTextEncoder
from tests.core._stacks import DictStack, make_step_inputs, mta_config


@dataclass
class L2Config:
    enabled: bool = True
    weight: float = 0.5
    tap: Any = None
    in_dim: int | None = None
    out_dim: int = 4


class L2Head(nn.Module):
    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(in_dim, out_dim)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.proj(features).pow(2).sum(-1).mean()


class L2Objective(Objective):
    name = "l2"
    config_class = L2Config
    dimensions = {"l2_in": "in_dim"}

    def tap_specs(self) -> dict[str, TapSpec]:
        return {"l2": TapSpec.coerce(self.config.tap, "mta.l2.tap")}

    def probe_dimensions(self) -> dict[str, int]:
        return {"l2_in": last_dim(self.mta.taps["l2"].get(), "l2", 2)}

    def build_head(self, dims):
        return L2Head(dims["l2_in"], self.config.out_dim)

    def rows(self) -> dict[str, int]:
        return self.tap_rows("l2")

    def compute(self, batch: StepBatch) -> ObjectiveTerm:
        features = self.tapped("l2")[batch.keep]
        return ObjectiveTerm(self.head(features), {"l2_norm": features.detach().norm(dim=-1).mean()})

    def diagnostics(self, out) -> dict[str, float]:
        return {"l2_rows": float(out.num_objects)}


@pytest.fixture
def l2():
    register_objective(L2Objective)
    yield L2Objective
    unregister_objective("l2")


def _config(**l2: Any) -> dict:
    return {**mta_config(DictStack), "l2": {"tap": "caption_head.box_proj", **l2}}


def _step(model: DictStack, mta: MTA, seed: int = 0):
    x, qi, tokens, mask, captions = make_step_inputs(seed=seed)
    with mta.step():
        model.forward_train(x, qi, tokens)
        return mta.compute(captions=captions, query_index=qi, caption_mask=mask)


def test_registered_objective_attaches_trains_logs_and_detaches_to_the_bare_model(l2):
    torch.manual_seed(0)
    model = DictStack()
    bare_keys = list(model.state_dict())
    x, qi, tokens, _, _ = make_step_inputs()
    mta = MTA.attach(model, _config(), text_encoder=HashingTextEncoder(12),
                     probe=lambda: model.forward_train(x, qi, tokens))
    assert [o.name for o in mta.objectives] == ["bla", "dca", "l2"]
    assert isinstance(model.mta.l2, L2Head) and model.mta.l2.proj.in_features == DictStack.dim  # probed width
    assert "mta.l2.proj.weight" in model.state_dict() and "mta.bla.proj.0.weight" in model.state_dict()

    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    before = model.mta.l2.proj.weight.detach().clone()
    out = _step(model, mta)
    assert list(out.terms) == ["bla", "dca", "l2"] and out.weights["l2"] == 0.5
    terms = out.loss_dict()
    assert list(terms) == ["loss_mta_bla", "loss_mta_dca", "loss_mta_l2"]
    assert torch.allclose(sum(terms.values()), out.loss)
    values = mta.diagnostics(out)
    assert {"l2", "l2_norm", "l2_rows"} <= set(values) and not any("loss" in k for k in values)
    out.loss.backward()
    opt.step()
    assert not torch.equal(model.mta.l2.proj.weight, before)  # the new head trained

    mta.detach()
    assert list(model.state_dict()) == bare_keys and not hasattr(model, "mta")
    assert sum(len(m._forward_hooks) for m in model.modules()) == 0


def test_objective_section_is_read_from_a_hydra_node_and_compared(l2):
    node = OmegaConf.create(_config(weight=0.25, in_dim=16))
    cfg = MTAConfig.from_dict(node)
    assert cfg.objectives["l2"] == L2Config(weight=0.25, tap="caption_head.box_proj", in_dim=16) and cfg.active
    assert MTAConfig.from_dict(_config(weight=0.5, in_dim=16)).differences(cfg) == ["l2.weight"]
    assert cfg.differences(MTAConfig.from_dict(mta_config(DictStack))) == ["l2"]
    with pytest.raises(MTAConfigError, match=r"Unknown key\(s\) \['widht'\] in `mta.l2`"):
        MTAConfig.from_dict(_config(widht=3))
    with pytest.raises(MTAConfigError, match=r"`mta.l2.weight` to be a number >= 0"):
        MTAConfig.from_dict(_config(weight=-1.0))
    # without its section, the objective is off; only BLA and DCA are on by default
    assert MTAConfig.from_dict(mta_config(DictStack)).objectives == {}
    only = MTAConfig.from_dict({"bla": {"enabled": False}, "dca": {"enabled": False}, "l2": {"tap": "m"}})
    assert only.active


def test_an_unregistered_section_is_an_unknown_key():
    assert "l2" not in registered_objectives()
    with pytest.raises(MTAConfigError, match=r"Unknown key\(s\) \['l2'\] in `mta`"):
        MTAConfig.from_dict(_config())


def test_registration_refuses_a_taken_name_or_a_section_without_enabled_and_weight():
    class Seed(L2Objective):
        name = "seed"

    class OtherBLA(L2Objective):
        name = "bla"

    @dataclass
    class Bare:
        tap: Any = None

    class NoWeight(L2Objective):
        name = "noweight"
        config_class = Bare

    for kind in (Seed, OtherBLA):
        with pytest.raises(MTAConfigError, match="is taken"):
            register_objective(kind)
    with pytest.raises(MTAConfigError, match="`enabled` and `weight`"):
        register_objective(NoWeight)
    assert list(registered_objectives()) == ["bla", "dca"]


class LitStack(MTAMixin, pl.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.stack = DictStack()

    def mta_probe_forward(self) -> None:
        x, qi, tokens, _, _ = make_step_inputs()
        self.stack.forward_train(x, qi, tokens)

    def training_step(self, batch, batch_idx):
        x, qi, tokens, mask, captions = make_step_inputs(seed=batch_idx)
        out, _ = self.stack.forward_train(x, qi, tokens)
        base = out["all_cls_scores"][-1].pow(2).mean()
        return base + self.mta_loss(captions=captions, query_index=qi, caption_mask=mask)

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=1e-2)


def test_the_lightning_callback_logs_the_new_term_and_checkpoints_its_head(l2, tmp_path: Path):
    cfg = {k: _prefixed(v) for k, v in _config().items()}
    model = LitStack()
    trainer = pl.Trainer(default_root_dir=tmp_path, max_steps=2, accelerator="cpu", devices=1,
                         logger=CSVLogger(tmp_path), enable_progress_bar=False, enable_model_summary=False,
                         log_every_n_steps=1, enable_checkpointing=False,
                         callbacks=[MTACallback(cfg, text_encoder=HashingTextEncoder(12))])
    loader = torch.utils.data.DataLoader(list(range(2)), batch_size=1)
    trainer.fit(model, loader)
    with open(Path(trainer.logger.log_dir) / "metrics.csv") as handle:
        columns = set(next(csv.DictReader(handle)))
    assert {"train/mta/l2_step", "train/mta/l2_norm_step", "train/mta/bla_step"} <= columns
    assert any(k.startswith("mta.l2.") for k in model.state_dict())
    assert get_mta(model).stats.steps == 2


def _prefixed(section: Any) -> Any:
    """The section with its tap paths under the LightningModule's ``stack.``."""
    if not isinstance(section, dict):
        return section
    out = dict(section)
    for key in ("tap", "cls_tap", "box_tap", "caption_tap"):
        value = out.get(key)
        if isinstance(value, str):
            out[key] = "stack." + value
        elif isinstance(value, dict):
            out[key] = {**value, "module": "stack." + value["module"]}
    return out
