"""``torch.compile`` with MTA: attach first, then compile; attaching to a compiled model is refused.

* Attached before compiling (``backend="aot_eager"``: dynamo + AOT autograd, no C++ compiler needed), the taps'
  hooks are traced into the compiled forward: three SGD steps give the losses and weights of the eager run
  (within 1e-6). This holds for ``torch.compile(model)`` (an ``OptimizedModule`` wrapper) and for the in-place
  ``model.compile()``.
* torch (2.13) silently ignores a forward hook registered after the first compiled call (checked below on a bare
  ``nn.Sequential``), so :meth:`MTA.attach` raises :class:`~mta_plugin.errors.MTAError` naming the compiled
  module — the root, an ancestor of a tap, or the tapped module itself — and leaves the model untouched.
* Exporting after compiled training still gives the bare model's ``torch.export`` graph, state_dict and outputs.
"""

from __future__ import annotations

from contextlib import nullcontext

import pytest
import torch
from torch import nn

from mta_plugin import MTA, compare_to_bare, inference_state_dict
from mta_plugin.errors import MTAError, MTAWarning
from mta_plugin.export import export_program, graph_signature
from mta_plugin.text import HashingTextEncoder
from tests.scale._scale_helpers import ToyStack, collate_toy, forward_hook_count, toy_losses, toy_mta_config, toy_sample

BACKEND = "aot_eager"


class Root(nn.Module):
    """``forward(x)`` is the inference graph; ``forward(x, batch)`` the training losses (one compiled callable)."""

    def __init__(self) -> None:
        super().__init__()
        self.stack = ToyStack()

    def forward(self, x: torch.Tensor, batch: dict | None = None):
        if batch is None:
            return self.stack(x)
        return toy_losses(self.stack, batch)[0]


def _batches() -> list[dict]:
    return [collate_toy([toy_sample(3 * i + j, seed=1, objects=2) for j in range(3)]) for i in range(3)]


def _train(how: str | None) -> tuple[Root, list[tuple[float, float]]]:
    torch.manual_seed(0)
    root = Root()
    mta = MTA.attach(root, toy_mta_config(), text_encoder=HashingTextEncoder(dim=12))
    if how == "wrapper":
        call = torch.compile(root, backend=BACKEND)
    else:
        call = root
        if how == "in_place":
            root.compile(backend=BACKEND)
    opt = torch.optim.SGD(root.parameters(), lr=0.05)
    losses = []
    for batch in _batches():
        with mta.step():
            base = call(batch["x"], batch)
            out = mta.compute(captions=batch["captions"], query_index=batch["query_index"],
                              caption_mask=batch["caption_mask"], valid=batch["valid"])
            (base + out.loss).backward()
        losses.append((float(base), float(out.loss)))
        opt.step()
        opt.zero_grad()
    return root, losses


@pytest.fixture(scope="module")
def eager() -> tuple[Root, list[tuple[float, float]]]:
    return _train(None)


@pytest.mark.parametrize("how", ["wrapper", "in_place"])
def test_attached_before_compile_trains_like_eager_and_exports_bare(how: str, eager) -> None:
    ref_root, ref_losses = eager
    root, losses = _train(how)
    assert all(mta > 0 for _, mta in losses)  # the taps fired inside the compiled forward
    assert max(abs(a - b) for p, q in zip(losses, ref_losses) for a, b in zip(p, q)) <= 1e-6
    ref_state = ref_root.state_dict()
    assert max((v - ref_state[k]).abs().max().item() for k, v in root.state_dict().items()) <= 1e-6
    # export after compiled training: exactly the bare model
    x = _batches()[0]["x"]
    bare = Root()
    # re-attaching after the export re-registers hooks on a model compiled in place: MTA says so
    warns = pytest.warns(MTAWarning, match="Re-attaching MTA hooks while `<root>`")
    with warns if how == "in_place" else nullcontext():
        bare.load_state_dict(inference_state_dict(root), strict=True)
        report = compare_to_bare(root, bare, (x,))
        assert graph_signature(export_program(root, (x,))) == graph_signature(export_program(bare, (x,)))
    assert report.ok, report.as_dict()
    assert hasattr(root, "mta") and forward_hook_count(root) == 4  # restored after the export


def _compiled(where: str) -> nn.Module:
    root = Root()
    if where == "root_wrapper":
        return torch.compile(root, backend=BACKEND)
    if where == "root_in_place":
        root.compile(backend=BACKEND)
    elif where == "ancestor":
        root.stack.caption_head = torch.compile(root.stack.caption_head, backend=BACKEND)
    elif where == "tapped_module":
        root.stack.det_head.compile(backend=BACKEND)
    return root


@pytest.mark.parametrize(("where", "named"), [
    ("root_wrapper", r"`<root>` \(a torch.compile wrapper \(OptimizedModule\) around `Root`\)"),
    ("root_in_place", r"`<root>` \(`Root.compile\(\)` was called on it\)"),
    ("ancestor", r"`stack.caption_head` \(a torch.compile wrapper \(OptimizedModule\) around `ToyCaptionHead`\)"),
    ("tapped_module", r"`stack.det_head` \(`ToyDetHead.compile\(\)` was called on it\)"),
])
def test_attach_after_compile_is_refused_naming_the_module(where: str, named: str) -> None:
    model = _compiled(where)
    x = _batches()[0]["x"]
    model(x)  # the first compiled call: hooks registered from now on would be ignored
    with pytest.raises(MTAError, match=r"Expected MTA to attach before `torch.compile`, but " + named):
        MTA.attach(model, toy_mta_config(), text_encoder=HashingTextEncoder(dim=12))
    assert forward_hook_count(model) == 0 and not hasattr(model, "mta")


def test_torch_ignores_hooks_registered_after_the_first_compiled_call() -> None:
    """The fact the refusal rests on; if torch ever honours late hooks, this test says so."""
    net = nn.Sequential(nn.Linear(3, 3), nn.ReLU(), nn.Linear(3, 2))
    compiled = torch.compile(net, backend="eager")
    compiled(torch.randn(2, 3))
    fired: list[int] = []
    net[0].register_forward_hook(lambda module, args, out: fired.append(1))
    compiled(torch.randn(2, 3))
    assert fired == []
    net(torch.randn(2, 3))  # the same hook on the uncompiled call path fires
    assert fired == [1]
