"""The negatives benchmark's single-process emulation of gathered DCA equals two real gloo ranks."""

from __future__ import annotations

import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from mta_plugin.losses import clip_contrastive_loss
from tests._scripts import load_script


def _bench():
    return load_script("benchmarks/bench_dca_negatives.py")


def _features(seed: int = 0) -> tuple[torch.nn.Linear, torch.Tensor, torch.Tensor]:
    torch.manual_seed(seed)
    return torch.nn.Linear(6, 4), torch.randn(16, 6), torch.randn(16, 4)


def _rank(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        layer, x, b = _features()
        local = slice(rank * 8, (rank + 1) * 8)
        loss, _ = clip_contrastive_loss(layer(x[local]), b[local], 10.0, gather=True)
        loss.backward()
        grad = layer.weight.grad.clone()
        dist.all_reduce(grad)  # what DDP does: average the ranks' gradients
        if rank == 0:
            torch.save({"grad": grad / world, "loss": loss.detach()}, out)
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_gathered_emulation_matches_two_gloo_ranks(tmp_path):
    out = str(tmp_path / "rank0.pt")
    mp.start_processes(_rank, args=(2, _free_port(), out), nprocs=2, join=True, start_method="spawn")
    real = torch.load(out, weights_only=True)
    layer, x, b = _features()
    bench = _bench()
    loss = bench.gathered_rank_losses(layer(x), b, torch.tensor(10.0), world=2)
    loss.backward()
    torch.testing.assert_close(layer.weight.grad, real["grad"], rtol=1e-5, atol=1e-7)
    local = bench.local_rank_losses(layer(x), b, torch.tensor(10.0), world=2)
    assert not torch.allclose(local, loss)  # the two arms really differ
