"""Cross-rank negatives of the CLIP loss and FSDP sharding of the heads, in one 2-process gloo spawn.

* ``clip_contrastive_loss(..., gather=True)`` on uneven ranks equals a hand computation on the
  concatenated rows (local rows keep their gradient, the other ranks' rows are constants), and a rank
  with no rows — or every rank with none — takes part in the collectives instead of leaving the
  others waiting (a hang before the fix).
* FSDP: ``FullyShardedDataParallel`` (what Lightning's ``FSDPStrategy`` wraps with; Lightning allows
  that strategy on GPUs only) and ``fully_shard`` (FSDP2) shard a toy stack with the MTA heads
  attached; three training steps on both ranks give the losses and parameters of a one-process run
  of the same steps. Lightning runs ``training_step`` inside the wrapped module's forward; the
  ``TrainStep`` module below does the same, so the heads are used while their parameters are unsharded.
"""

from __future__ import annotations

import os
from datetime import timedelta
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn.functional as F

from mta_plugin import MTA
from mta_plugin.losses import clip_contrastive_loss
from mta_plugin.text import HashingTextEncoder
from tests.scale._scale_helpers import ToyScenes, ToyStack, collate_toy, free_port, toy_losses, toy_mta_config

pytestmark = pytest.mark.slow

ROWS = {"uneven": (3, 5), "rank1_empty": (4, 0), "both_empty": (0, 0)}
DIM, SCALE, STEPS = 6, 7.0, 3


def _features(case: str, rank: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(10 * list(ROWS).index(case) + rank)
    rows = ROWS[case][rank]
    return torch.randn(rows, DIM, generator=g), torch.randn(rows, DIM, generator=g)


class TrainStep(torch.nn.Module):
    """The whole training step as one forward (as Lightning's strategy wrapper calls ``training_step``)."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.stack = ToyStack()
        self.controller: MTA | None = None

    def forward(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        assert self.controller is not None
        with self.controller.step():
            base, _, _ = toy_losses(self.stack, batch)
            out = self.controller.compute(captions=batch["captions"], query_index=batch["query_index"],
                                          caption_mask=batch["caption_mask"], valid=batch["valid"])
        return base + out.loss, out.loss.detach()


def _train_step_module() -> TrainStep:
    module = TrainStep()
    module.controller = MTA.attach(module, toy_mta_config(), text_encoder=HashingTextEncoder(dim=12))
    return module


def _batches() -> list[dict]:
    data = ToyScenes(2 * STEPS, seed=4)
    return [collate_toy([data[2 * i], data[2 * i + 1]]) for i in range(STEPS)]


def _train(model: torch.nn.Module) -> list[list[float]]:
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    losses = []
    for batch in _batches():
        loss, mta = model(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append([float(loss.detach()), float(mta)])
    return losses


def _full_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    out = {}
    for name, p in module.named_parameters():
        value = p.full_tensor() if hasattr(p, "full_tensor") else p
        out[name] = value.detach().clone()
    return out


def _gather_cases(rank: int, out: Path) -> None:
    for case in ROWS:
        a, b = (t.requires_grad_() for t in _features(case, rank))
        scale = torch.tensor(SCALE, requires_grad=True)
        loss, top1 = clip_contrastive_loss(a, b, scale, gather=True)
        loss.backward()
        torch.save({"loss": loss.detach(), "top1": top1, "a_grad": a.grad, "b_grad": b.grad,
                    "scale_grad": scale.grad}, out / f"gather-{case}-rank{rank}.pt")


def _fsdp_runs(rank: int, world: int, out: Path) -> None:
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import FullyShardedDataParallel, fully_shard

    model = FullyShardedDataParallel(_train_step_module(), device_id=torch.device("cpu"), use_orig_params=True)
    losses = _train(model)
    with FullyShardedDataParallel.summon_full_params(model):
        state = _full_state(model.module)
    torch.save({"losses": losses, "state": state}, out / f"fsdp1-rank{rank}.pt")

    model = _train_step_module()
    mesh = init_device_mesh("cpu", (world,))
    fully_shard(model.mta.bla, mesh=mesh)  # the heads as their own units, then the root
    fully_shard(model.mta.dca, mesh=mesh)
    fully_shard(model, mesh=mesh)
    sharded = sum(type(p).__name__ == "DTensor" for p in model.mta.parameters())
    losses = _train(model)
    torch.save({"losses": losses, "state": _full_state(model), "sharded_head_params": sharded},
               out / f"fsdp2-rank{rank}.pt")


def _worker(rank: int, world: int, port: int, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    # a short timeout: a rank left waiting in a collective fails the test in seconds, not in 30 minutes
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=timedelta(seconds=30))
    try:
        _gather_cases(rank, Path(out_dir))
        _fsdp_runs(rank, world, Path(out_dir))
        # both ranks done with every collective before either tears its group down: a rank that destroyed the
        # group while the other still had gloo traffic in flight aborted ("terminate called without an active
        # exception") after all results were written, once in a clean-clone .ci/run
        dist.barrier()
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def spawned(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("distributed")
    mp.spawn(_worker, args=(2, free_port(), str(out)), nprocs=2, join=True)
    return out


def _hand_clip_loss(case: str, rank: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The loss of ``rank`` written out: its rows against every rank's rows, other ranks constant."""
    feats = [_features(case, r) for r in range(2)]
    a, b = (t.clone().requires_grad_() for t in feats[rank])
    a_all = [F.normalize(a if r == rank else feats[r][0], dim=-1) for r in range(2)]
    b_all = [F.normalize(b if r == rank else feats[r][1], dim=-1) for r in range(2)]
    offset = sum(ROWS[case][:rank])
    rows = ROWS[case][rank]
    ab = SCALE * a_all[rank] @ torch.cat(b_all).t()
    ba = SCALE * b_all[rank] @ torch.cat(a_all).t()
    picked = torch.arange(rows) + offset
    ce_ab = (torch.logsumexp(ab, dim=1) - ab[torch.arange(rows), picked]).mean()
    ce_ba = (torch.logsumexp(ba, dim=1) - ba[torch.arange(rows), picked]).mean()
    loss = 0.5 * (ce_ab + ce_ba)
    loss.backward()
    return loss.detach(), a.grad, b.grad


def test_gathered_negatives_equal_the_hand_computed_loss_on_uneven_ranks(spawned):
    for rank in range(2):
        got = torch.load(spawned / f"gather-uneven-rank{rank}.pt", weights_only=True)
        loss, a_grad, b_grad = _hand_clip_loss("uneven", rank)
        torch.testing.assert_close(got["loss"], loss, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(got["a_grad"], a_grad, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(got["b_grad"], b_grad, rtol=1e-5, atol=1e-6)
        # more negatives than the local rows alone: the gathered loss differs from the local one
        a, b = _features("uneven", rank)
        local, _ = clip_contrastive_loss(a, b, SCALE)
        assert abs(float(local) - float(loss)) > 1e-3


def test_a_rank_without_rows_joins_the_gather_instead_of_hanging(spawned):
    full = torch.load(spawned / "gather-rank1_empty-rank0.pt", weights_only=True)
    loss, a_grad, _ = _hand_clip_loss("rank1_empty", 0)
    torch.testing.assert_close(full["loss"], loss, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(full["a_grad"], a_grad, rtol=1e-5, atol=1e-6)
    for case, rank in (("rank1_empty", 1), ("both_empty", 0), ("both_empty", 1)):
        empty = torch.load(spawned / f"gather-{case}-rank{rank}.pt", weights_only=True)
        assert float(empty["loss"]) == 0.0 and empty["a_grad"].shape == (0, DIM)
        assert float(empty["scale_grad"]) == 0.0  # connected (a gradient exists) but zero


@pytest.mark.parametrize("kind", ["fsdp1", "fsdp2"])
def test_fsdp_sharded_training_equals_one_process(spawned, kind):
    reference = _train_step_module()
    expected_losses = _train(reference)
    expected = _full_state(reference)
    assert any(m > 0 for _, m in expected_losses)
    for rank in range(2):
        got = torch.load(spawned / f"{kind}-rank{rank}.pt", weights_only=True)
        torch.testing.assert_close(torch.tensor(got["losses"]), torch.tensor(expected_losses), rtol=1e-6, atol=1e-7)
        assert {k.replace("_fsdp_wrapped_module.", "") for k in got["state"]} == set(expected)
        for name, value in got["state"].items():
            torch.testing.assert_close(value, expected[name.replace("_fsdp_wrapped_module.", "")],
                                       rtol=1e-5, atol=1e-6, msg=name)
        if kind == "fsdp2":
            assert got["sharded_head_params"] == len(list(reference.mta.parameters()))

