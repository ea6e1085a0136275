"""`mta_plugin.integrations.mmcv` without mmcv: the framework-free parts work, the hooks say what is missing.

The mmcv 1.7.2 runner tests are in tests/mmcv1 (their own environment: `bash tests/mmcv1/run.sh`).
"""

from __future__ import annotations

import doctest
import importlib.util
import warnings

import pytest
import torch
from torch import nn

if importlib.util.find_spec("mmcv") is not None:
    pytest.skip("mmcv is installed here: this file checks the module without it", allow_module_level=True)

import mta_plugin.integrations.mmcv as mmcv_integration  # noqa: E402
from mta_plugin.errors import MTAConfigError, MTAWarning  # noqa: E402
from mta_plugin.text import HashingTextEncoder  # noqa: E402


class Stack(nn.Module):
    """A detector whose `init_weights` re-initialises every Linear from the global stream, as init_cfg does."""

    def __init__(self) -> None:
        super().__init__()
        self.qformer = nn.Sequential(nn.Linear(6, 8), nn.Linear(8, 8))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.qformer(x)

    def init_weights(self) -> None:
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)


MTA_CFG = {"bla": {"tap": "qformer.{layer_index}", "layer": 1, "in_dim": 8}, "dca": {"enabled": False}}


def test_the_hooks_need_mmcv_1x_and_say_how_to_install_it():
    with pytest.raises(ModuleNotFoundError, match=r"MTAOptimizerHook.*mmcv 1\.x.*mmcv is not installed.*mmcv==1\.7\.2"):
        from mta_plugin.integrations.mmcv import MTAOptimizerHook  # noqa: F401
    with pytest.raises(AttributeError):
        mmcv_integration.no_such_name  # noqa: B018


def test_docstring_examples():
    result = doctest.testmod(mmcv_integration)
    assert result.failed == 0 and result.attempted >= 6


def test_attach_mta_guards_init_weights_and_returns_none_without_mta():
    torch.manual_seed(0)
    model = Stack()
    mta = mmcv_integration.attach_mta(model, MTA_CFG, text_encoder=HashingTextEncoder(dim=4))
    heads = {k: v.clone() for k, v in model.mta.state_dict().items()}
    model.init_weights()
    assert all(torch.equal(v, heads[k]) for k, v in model.mta.state_dict().items())  # heads untouched
    torch.manual_seed(0)
    bare = Stack()
    bare.init_weights()
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in bare.state_dict().items())  # as without MTA
    assert mta.attached and model.mta is mta.heads
    assert mmcv_integration.attach_mta(Stack(), None) is None
    assert mmcv_integration.attach_mta(Stack(), {**MTA_CFG, "enabled": False}) is None


def test_attach_mta_needs_the_widths_and_warns_only_for_mmcv_configs():
    with pytest.raises(MTAConfigError, match=r"`mta.bla.in_dim`.*probe"):
        mmcv_integration.attach_mta(Stack(), {**MTA_CFG, "bla": {"tap": "qformer.{layer_index}", "layer": 1}})
    quoted = {**MTA_CFG, "bla": {"tap": {"module": "qformer.{layer_index}", "select": "[:, 0]"}, "layer": 1,
                                 "in_dim": 8}, "exclude_captions": ["it's"]}
    with warnings.catch_warnings():
        warnings.simplefilter("error", MTAWarning)
        mmcv_integration.attach_mta(Stack(), quoted, text_encoder=HashingTextEncoder(dim=4))  # a plain dict
    assert mmcv_integration.unprintable_strings({"a": {"b": "x['k']"}, "c": ["it's"], "d": [{"e": "'"}]}) == [
        "a.b", "d[0].e"]


def test_mta_loss_dict_has_the_same_keys_on_a_skipped_step():
    model = Stack()
    mta = mmcv_integration.attach_mta(model, MTA_CFG, text_encoder=HashingTextEncoder(dim=4))
    with mta.step():
        model(torch.randn(3, 6))
        out = mta.compute(captions=["a car", "a bus", "a van"])
    computed = mmcv_integration.mta_loss_dict(mta, out)
    skipped = mmcv_integration.mta_loss_dict(mta, type(out)(out.loss.detach() * 0, skipped=True))
    assert list(computed) == list(skipped) == ["loss_mta", "mta_bla", "mta_num_objects"]
    assert computed["loss_mta"].requires_grad and not computed["mta_bla"].requires_grad
    assert float(computed["mta_num_objects"]) == 3.0 and float(skipped["mta_bla"]) == 0.0
