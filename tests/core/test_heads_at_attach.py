"""The heads MTA attaches are the heads its config describes, initialised on a CPU stream seeded with ``mta.seed``.

README: "the heads initialise from their own CPU stream seeded with ``mta.seed``"; the objectives are built in
registry order (BLA, then DCA). The expected heads here are built by hand from the documented classes and
their documented defaults, on ``torch.manual_seed(mta.seed)``: a head weight changed at attach (or a head built
from another stream, with another default, in another order) shows as a tensor that differs. This pins the
initial values: a refactor that changes them changes every run's numbers for the same seed, and must say so.
"""

from __future__ import annotations

import pytest
import torch

from mta_plugin import MTA
from mta_plugin.heads import BLAHead, DCAHead
from tests.core._pairing import BOX, TEXT_DIM, C, D, PairStack, V, mta_config, text_encoder


def _documented_heads(seed: int) -> dict[str, dict[str, torch.Tensor]]:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        bla = BLAHead(in_dim=D, text_dim=TEXT_DIM)  # objective mse, init auto: a zero last layer
        dca = DCAHead(num_classes=C, box_dim=BOX, caption_dim=V, dim=8, num_prompts=4,
                      caption_projection="low_rank")
    return {"bla": bla.state_dict(), "dca": dca.state_dict()}


@pytest.mark.parametrize(("global_seed", "mta_seed"), [(0, 0), (5, 0), (0, 7)])
def test_attached_heads_are_the_documented_heads_of_mta_seed(global_seed, mta_seed):
    torch.manual_seed(global_seed)
    model = PairStack()
    MTA.attach(model, {**mta_config(), "seed": mta_seed}, text_encoder=text_encoder())
    want = _documented_heads(mta_seed)
    for name in ("bla", "dca"):
        got = getattr(model.mta, name).state_dict()
        assert list(got) == list(want[name]), name
        differ = [k for k in got if not torch.equal(got[k], want[name][k])]
        assert not differ, f"{name}: {differ}"
    last = [m for m in model.mta.bla.proj.modules() if isinstance(m, torch.nn.Linear)][-1]
    assert not last.weight.any() and not last.bias.any()  # BLA's documented zero last layer (mse, init auto)


def test_the_check_can_tell_two_seeds_apart():
    a, b = _documented_heads(0), _documented_heads(7)
    assert any(not torch.equal(a["dca"][k], b["dca"][k]) for k in a["dca"])
    assert any(not torch.equal(a["bla"][k], b["bla"][k]) for k in a["bla"])
