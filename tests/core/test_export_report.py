"""Issue 9, item 2: ``compare_to_bare`` compares any output pytree and names the first difference."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import NamedTuple

import lightning.pytorch as pl
import pytest
import torch
from torch import nn
from transformers.utils import ModelOutput

from mta_plugin import MTA, MTAMixin, compare_to_bare
from mta_plugin.export import compare_outputs, flatten_outputs
from mta_plugin.text import HashingTextEncoder


@dataclass
class Detections:
    scores: torch.Tensor
    boxes: torch.Tensor


torch.export.register_dataclass(Detections)


class Pair(NamedTuple):
    first: torch.Tensor
    second: torch.Tensor


@dataclass
class HFDetections(ModelOutput):
    scores: torch.Tensor | None = None
    boxes: torch.Tensor | None = None


class Net(nn.Module):
    """A detector whose output type is chosen per test; ``block`` is the tapped module."""

    def __init__(self, kind: str) -> None:
        super().__init__()
        self.kind = kind
        self.block = nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8))
        self.cls = nn.Linear(8, 3)
        self.box = nn.Linear(8, 2)

    def forward(self, x: torch.Tensor):
        h = self.block(x)
        scores, boxes = self.cls(h), self.box(h)
        if self.kind == "dataclass":
            return Detections(scores, boxes)
        if self.kind == "namedtuple":
            return Pair(scores, boxes)
        if self.kind == "modeloutput":
            return HFDetections(scores=scores, boxes=boxes)
        return {"det": [scores, (boxes, {"sum": boxes.sum(-1)})]}


CFG = {"bla": {"tap": "block", "layer": 1, "in_dim": 8}, "dca": {"enabled": False}}


def _attached(kind: str):
    torch.manual_seed(0)
    model = Net(kind)
    bare = copy.deepcopy(model)
    MTA.attach(model, CFG, text_encoder=HashingTextEncoder(4))
    return model, bare


@pytest.mark.parametrize("kind", ["dataclass", "namedtuple", "modeloutput", "nested"])
def test_every_output_pytree_is_compared(kind):
    model, bare = _attached(kind)
    report = compare_to_bare(model, bare, (torch.randn(5, 4),))
    assert report.ok, report.summary
    assert report.max_abs_diff == 0.0 and report.num_output_tensors == (3 if kind == "nested" else 2)
    assert report.summary.startswith("identical") and report.as_dict()["summary"] == report.summary


@pytest.mark.parametrize("kind", ["dataclass", "namedtuple", "modeloutput", "nested"])
def test_a_changed_weight_is_reported_at_its_output_leaf(kind):
    model, bare = _attached(kind)
    with torch.no_grad():
        bare.box.bias[1] += 0.25
    report = compare_to_bare(model, bare, (torch.randn(5, 4),))
    assert not report.ok and report.graph_identical
    assert report.state_dict_difference == "state_dict `box.bias`: values differ from the bare model's"
    leaf = {"dataclass": "out.boxes", "namedtuple": "out.second", "modeloutput": "out.boxes",
            "nested": "out['det'][1][0]"}[kind]
    assert report.output_difference == f"output `{leaf}`: max abs difference 0.25"
    assert report.max_abs_diff == pytest.approx(0.25)
    assert leaf in report.summary


def test_flatten_paths_and_structure_mismatches():
    leaves, containers = flatten_outputs(Detections(torch.zeros(1), torch.ones(2)))
    assert [p for p, _ in leaves] == ["out.scores", "out.boxes"] and containers == [("out", "Detections")]
    same, diff, first, _ = compare_outputs((torch.zeros(2),), [torch.zeros(2)])
    assert not same and diff == float("inf")
    assert first == "output `out` is a tuple in the model vs a list in the bare model"
    same, _, first, _ = compare_outputs((torch.zeros(2), torch.zeros(1)), (torch.zeros(2),))
    assert not same and "2 output leaf(s) in the model vs 1" in first and "`out[1]`" in first
    same, _, first, _ = compare_outputs({"a": torch.zeros(2)}, {"b": torch.zeros(2)})
    assert first == "output leaf `out['a']` in the model vs `out['b']` in the bare model"
    same, _, first, _ = compare_outputs((torch.zeros(2), 3), (torch.zeros(2), 4))
    assert not same and first == "output `out[1]`: 3 vs 4"
    assert compare_outputs((None,), (None,))[2] == "the outputs contain no tensor to compare"


def test_a_state_dict_difference_names_the_key():
    model, bare = _attached("dataclass")
    bare.cls.register_buffer("extra", torch.zeros(1))
    report = compare_to_bare(model, bare, (torch.randn(5, 4),))
    assert not report.state_dict_identical
    want = "state_dict key #9: `box.weight` in the model vs `cls.extra` in the bare model"
    assert report.state_dict_difference == want
    from mta_plugin.export import _state_dict_difference

    shapes = _state_dict_difference({"w": torch.zeros(2, 3)}, {"w": torch.zeros(3, 2)})
    assert shapes == "state_dict `w`: torch.float32 (2, 3) in the model vs torch.float32 (3, 2) in the bare model"


class BareStack(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.block = nn.Linear(4, 8)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class Composed(MTAMixin, pl.LightningModule, BareStack):
    """The pitfall: ``forward`` comes from ``LightningModule`` (``*args, **kwargs``), then BareStack's."""


class ComposedFixed(MTAMixin, pl.LightningModule, BareStack):
    def forward(self, x: torch.Tensor) -> torch.Tensor:  # the fix: the bare model's signature
        return BareStack.forward(self, x)


def test_inherited_lightning_forward_is_named_at_its_graph_node():
    torch.manual_seed(0)
    bare = BareStack()
    composed = Composed()
    composed.load_state_dict(bare.state_dict())
    MTA.attach(composed, CFG, text_encoder=HashingTextEncoder(4))
    report = compare_to_bare(composed, bare, (torch.randn(2, 4),))
    assert not report.graph_identical and report.outputs_bitwise_equal and report.state_dict_identical
    assert "`placeholder args_0` in the model vs `placeholder x` in the bare model" in report.graph_difference
    assert "LightningModule" in report.graph_difference and report.graph_difference in report.summary
    fixed = ComposedFixed()
    fixed.load_state_dict(bare.state_dict())
    MTA.attach(fixed, CFG, text_encoder=HashingTextEncoder(4))
    assert compare_to_bare(fixed, bare, (torch.randn(2, 4),)).ok


def test_a_given_program_is_not_exported_again():
    from mta_plugin import export_program

    model, bare = _attached("namedtuple")
    x = torch.randn(5, 4)
    program = export_program(model, (x,))
    assert compare_to_bare(model, bare, (x,), program=program).ok


def test_plain_torch_export_of_an_attached_model_ships_the_heads():
    """What the README warns of: the heads are a submodule, so a plain export carries every head tensor."""
    from mta_plugin import get_mta

    model, bare = _attached("namedtuple")
    x = torch.randn(5, 4)
    plain = torch.export.export(model.eval(), (x,), strict=False)
    heads = [k for k in plain.state_dict if k.startswith("mta.")]
    assert len(heads) == len(get_mta(model).heads.state_dict()) > 0
    report = compare_to_bare(model, bare, (x,), program=plain)
    assert not report.graph_identical and "`placeholder p_mta_" in report.graph_difference
    assert report.outputs_bitwise_equal  # the hooks are not armed: the computation itself is the bare one


class GridFromParameter(nn.Module):
    """Sizes its BEV grid from a parameter's value, as lift-splat-shoot does: torch.export cannot trace it."""

    def __init__(self) -> None:
        super().__init__()
        self.cells = nn.Parameter(torch.tensor(3.0), requires_grad=False)
        self.qformer = nn.Sequential(nn.Linear(4, 6), nn.Linear(6, 6))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        grid = torch.zeros(int(self.cells.item()), 4)  # data-dependent size
        return self.qformer(x + grid.sum())


def _attached_grid() -> tuple[nn.Module, nn.Module, MTA]:
    torch.manual_seed(0)
    model = GridFromParameter()
    bare = copy.deepcopy(model)
    cfg = {"bla": {"tap": "qformer.{layer_index}", "layer": 1, "in_dim": 6}, "dca": {"enabled": False}}
    return model, bare, MTA.attach(model, cfg, text_encoder=HashingTextEncoder(dim=4))


def test_an_untraceable_stack_gets_an_eager_proof_not_torchs_error():
    model, bare, mta = _attached_grid()
    x = torch.randn(2, 4)
    with pytest.raises(RuntimeError):  # the premise: torch.export cannot trace it (GuardOnDataDependentSymNode)
        torch.export.export(bare, (x,))
    report = compare_to_bare(model, bare, (x,))
    assert report.proof == "eager" and report.ok, report.summary
    assert report.export_error and "\n" not in report.export_error
    assert report.outputs_bitwise_equal and report.max_abs_diff == 0.0 and report.num_output_tensors == 1
    assert "eager proof" in report.summary and report.export_vs_eager_max_abs_diff is None
    assert mta.attached  # restored after the proof
    # the eager proof can fail: a bare model with other weights differs in state_dict values and outputs
    with torch.no_grad():
        bare.qformer[1].bias.add_(1.0)
    report = compare_to_bare(model, bare, (x,))
    assert report.proof == "eager" and not report.ok
    assert "qformer.1.bias" in report.state_dict_difference and not report.outputs_bitwise_equal


def test_an_mta_hook_left_behind_fails_the_eager_proof(monkeypatch):
    model, bare, mta = _attached_grid()
    monkeypatch.setattr(type(mta.taps), "detach", lambda self: None)  # a broken detach leaves the hooks on
    report = compare_to_bare(model, bare, (torch.randn(2, 4),))
    assert not report.ok and "MTA forward hook left on `qformer.0`" in report.module_tree_difference


def test_a_traceable_stack_reports_export_against_eager():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 6), nn.Linear(6, 6))
    bare = copy.deepcopy(model)
    MTA.attach(model, {"bla": {"tap": "{layer_index}", "layer": 1, "in_dim": 6}, "dca": {"enabled": False}},
               text_encoder=HashingTextEncoder(dim=4))
    report = compare_to_bare(model, bare, (torch.randn(3, 4),))
    assert report.ok and report.proof == "export" and report.export_error is None
    assert report.export_vs_eager_max_abs_diff is not None and report.export_vs_eager_max_abs_diff < 1e-5


def test_a_weight_outside_the_inference_outputs_is_compared_by_value():
    """A tapped captioner block is in the state_dict but not in the detection graph's outputs: a changed weight
    there leaves graph, keys, shapes and outputs equal, and must still fail the proof on the export path."""
    from tests.core._stacks import DictStack, make_step_inputs, mta_config

    torch.manual_seed(0)
    model = DictStack()
    bare = copy.deepcopy(model)
    MTA.attach(model, mta_config(DictStack), text_encoder=HashingTextEncoder(12))
    x = make_step_inputs()[0]
    assert compare_to_bare(model, bare, (x,)).ok
    with torch.no_grad():
        model.caption_head.visual_blocks[1].linear1.weight[0, 0] += 1e-3
    report = compare_to_bare(model, bare, (x,))
    assert report.proof == "export" and report.graph_identical and report.outputs_bitwise_equal
    assert not report.ok and not report.state_dict_identical
    assert report.state_dict_difference == (
        "state_dict `caption_head.visual_blocks.1.linear1.weight`: values differ from the bare model's")
    assert report.state_dict_difference in report.summary


def test_the_exported_programs_tensors_are_compared_by_value():
    """A program given with `program=` that carries other weights than the bare model's is reported, even where
    the detached model itself equals the bare one."""
    from mta_plugin import export_program

    model, bare = _attached("namedtuple")
    x = torch.randn(5, 4)
    other = copy.deepcopy(bare)
    with torch.no_grad():
        other.block[1].running_var.mul_(2.0)  # a buffer: eval-mode outputs change too, the check names the key
    program = export_program(other, (x,))
    report = compare_to_bare(model, bare, (x,), program=program)
    assert not report.ok and report.state_dict_difference == (
        "exported state_dict `block.1.running_var`: values differ from the bare model's")
