"""MTA off, and λ1 = λ2 = 0, train an mmengine stack with dropout and a shuffled sampler bitwise as the bare one.

``test_mmengine.py``'s tiny stack draws no random number and its sampler does not shuffle: an extra draw from the
global stream in MTA's disabled path (or while the heads train with zero weights) would pass there. Here dropout
draws every step, so a single extra draw anywhere moves every later mask, and the test shows that it would.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

pytest.importorskip("mmengine", reason="mmengine is not installed (pip install 'mta-plugin[mmengine]')")

from mmengine.hooks import Hook  # noqa: E402
from mmengine.registry import HOOKS, MODELS  # noqa: E402
from mmengine.runner import Runner  # noqa: E402
from torch import nn  # noqa: E402

from tests.integrations import _mmengine_stack as S  # noqa: E402


@MODELS.register_module(name="MTATinyDropoutStack", force=True)
class DropoutStack(S.TinyStack):
    """The tiny stack with dropout on the query features: the global torch stream is drawn every step."""

    def __init__(self, data_preprocessor=None, init_cfg=None) -> None:
        super().__init__(data_preprocessor=data_preprocessor, init_cfg=init_cfg)
        self.drop = nn.Dropout(0.3)

    def detect(self, inputs: torch.Tensor):
        h = self.drop(torch.tanh(self.encoder(inputs)))
        return h, self.cls_head(h), self.box_head(h)


@HOOKS.register_module(name="MTAExtraDrawHook", force=True)
class ExtraDraw(Hook):
    """One extra draw from the global torch stream before every step: what the tests must be able to see."""

    def before_train_iter(self, runner, batch_idx: int, data_batch=None) -> None:
        torch.rand(())


def _train(work_dir: Path, name: str, model: dict, **extra) -> dict[str, torch.Tensor]:
    cfg = S.runner_config(work_dir / name, model, max_iters=6, name=name, **extra)
    cfg["train_dataloader"]["sampler"]["shuffle"] = True
    cfg["default_hooks"] = {"checkpoint": None}
    runner = Runner(**cfg)
    runner.train()
    user = runner.model.model if hasattr(runner.model, "model") else runner.model
    return {k: v.detach().clone() for k, v in user.state_dict().items()
            if isinstance(v, torch.Tensor) and not k.startswith("mta.")}


def _differ(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> list[str]:
    assert a.keys() == b.keys()
    return [k for k in a if not torch.equal(a[k], b[k])]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, dict[str, torch.Tensor]]:
    work_dir = tmp_path_factory.mktemp("mmengine_random")
    zero = S.mta_config(bla={**S.mta_config()["bla"], "weight": 0.0}, dca={**S.mta_config()["dca"], "weight": 0.0})
    return {
        "bare": _train(work_dir, "bare", {"type": "MTATinyDropoutStack"}),
        "off": _train(work_dir, "off", S.wrapper_config(S.mta_config(enabled=False),
                                                        model={"type": "MTATinyDropoutStack"})),
        "zero": _train(work_dir, "zero", S.wrapper_config(zero, model={"type": "MTATinyDropoutStack"})),
        "extra_draw": _train(work_dir, "extra", {"type": "MTATinyDropoutStack"},
                             custom_hooks=[{"type": "MTAExtraDrawHook"}]),
    }


def test_one_extra_random_draw_changes_this_run(runs):
    """The premise: the stack's dropout makes any extra draw from the global stream visible in the weights."""
    assert _differ(runs["bare"], runs["extra_draw"])


def test_disabled_mta_with_dropout_and_a_shuffled_sampler_trains_bitwise_as_the_bare_model(runs):
    assert not _differ(runs["off"], runs["bare"])


def test_zero_weights_with_dropout_and_a_shuffled_sampler_train_bitwise_as_the_bare_model(runs):
    assert not _differ(runs["zero"], runs["bare"])
