"""The recipe under MMDistributedDataParallel: 2 CPU processes on gloo, ``find_unused_parameters=True``.

mmcv's ``MMDistributedDataParallel.train_step`` scatters only with ``device_ids`` (GPUs); on this CPU
machine ``_mmcv_stack.CPUDistributedDataParallel`` scatters to the CPU first (on GPUs mmcv does it
itself). Everything else is mmcv's: the wrapper's ``train_step``, the DDP reducer, the runner, the hooks.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
import torch

pytest.importorskip("mmcv.runner", reason="mmcv 1.x is not installed here: tests/mmcv1 run in their own "
                                          "environment, `bash tests/mmcv1/run.sh`")

from mta_plugin.integrations._mmcv_hooks import RNG_META_KEY  # noqa: E402
from tests.mmcv1 import _mmcv_stack as S  # noqa: E402


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _spawn(folder: Path, resume_from: str | None = None) -> list[dict]:
    folder.mkdir(parents=True)
    # fork: the ranks inherit the imported torch + mmcv (spawn would import them again in each)
    torch.multiprocessing.start_processes(S.ddp_worker, args=(2, _free_port(), str(folder), resume_from), nprocs=2,
                                          join=True, start_method="fork")
    return [torch.load(folder / f"rank{r}.pt", weights_only=False) for r in range(2)]


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> tuple[Path, list[dict]]:
    folder = tmp_path_factory.mktemp("ddp") / "straight"
    return folder, _spawn(folder)


def _different(a: dict, b: dict) -> list[str]:
    assert a.keys() == b.keys()
    return [k for k in a if not torch.equal(a[k], b[k])]


def test_ranks_stay_equal_heads_included_and_the_heads_train(straight):
    folder, ranks = straight
    assert ranks[0]["wrapper"] == "CPUDistributedDataParallel"
    assert _different(ranks[0]["start"], ranks[1]["start"]) != []  # the ranks were built differently...
    assert _different(ranks[0]["end"], ranks[1]["end"]) == []  # ...DDP broadcast rank 0's and all-reduced
    # (buffers are not synced: TOD3Cap passes broadcast_buffers=False, so each rank keeps its BatchNorm statistics)
    heads = [k for k in ranks[0]["end"] if k.startswith("mta.")]
    assert heads and all(not torch.equal(ranks[0]["end"][k], ranks[0]["start"][k]) for k in heads)
    lines = [json.loads(line) for line in (folder / "log.log.json").read_text().splitlines()]
    train = [line for line in lines if line.get("mode") == "train"]
    assert len(train) == 4  # 2 epochs x (8 samples / 2 ranks / 2 per batch)
    assert all({"loss_mta", "mta_bla", "mta_dca", "mta_grad_norm"} <= set(line) for line in train)


def test_each_ranks_random_state_is_saved_and_a_resume_continues_bitwise(straight):
    folder, ranks = straight
    meta = torch.load(folder / "epoch_1.pth", weights_only=True)["meta"]
    states = meta[RNG_META_KEY]
    assert len(states) == 2 and not torch.equal(states[0]["torch"], states[1]["torch"])  # seeded differently
    resumed = _spawn(folder.parent / "resumed", resume_from=str(folder / "epoch_1.pth"))
    for rank in range(2):
        assert _different(resumed[rank]["end"], ranks[rank]["end"]) == []  # every parameter, every rank
    # rank 0's buffers too (a checkpoint holds rank 0's: on resume rank 1 starts from rank 0's BatchNorm statistics)
    assert _different(resumed[0]["buffers"], ranks[0]["buffers"]) == []
