"""The metrics under a real 2-process gloo group, including a rank that saw no data."""

from __future__ import annotations

import json
import math
import os
import random
import socket

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from mta_plugin.metrics import DenseCaptioning, GTBoxCaptioning, NuScenesDetection
from mta_plugin.metrics.functional import dense_captioning, nuscenes_detection
from tests.metrics._metrics_helpers import caption, caption_scene, random_scene

SCORERS = ("bleu", "cider", "rouge")


def _data():
    rng, text_rng = np.random.default_rng(0), random.Random(0)
    det = [random_scene(rng, int(rng.integers(0, 30)), int(rng.integers(0, 80))) for _ in range(10)]
    for i, (_, target) in enumerate(det):
        target["meta"] = {"weather": ("sunny", "rainy")[i % 2], "time_of_day": "day"}
    cap = [caption_scene(rng, lambda: caption(text_rng), int(rng.integers(1, 8)), int(rng.integers(0, 10)))
           for _ in range(10)]
    for pred, target in cap:  # GT-box captions of a random subset of the GT objects (GTBoxCaptioning)
        index = sorted(rng.choice(len(target["captions"]), int(rng.integers(0, len(target["captions"]) + 1)),
                                  replace=False).tolist())
        pred.update(gt_box_index=torch.tensor(index, dtype=torch.long),
                    gt_box_captions=[caption(text_rng) for _ in index],
                    gt_box_nll=torch.from_numpy(rng.uniform(0, 30, len(index))),
                    gt_box_tokens=torch.from_numpy(rng.integers(1, 12, len(index))))
    return [p for p, _ in det], [t for _, t in det], [p for p, _ in cap], [t for _, t in cap]


SPLITS = {"all-on-rank-0": (slice(0, 10), slice(0, 0)), "uneven": (slice(0, 6), slice(6, 10))}


def _worker(rank: int, world: int, port: int, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        det_p, det_t, cap_p, cap_t = _data()
        for split, chunks in SPLITS.items():
            chunk = chunks[rank]
            det, cap, gt = NuScenesDetection(), DenseCaptioning(scorers=SCORERS), GTBoxCaptioning(scorers=SCORERS)
            if chunk.stop > chunk.start:  # rank 1 of "all-on-rank-0" never calls update
                det.update(det_p[chunk], det_t[chunk])
                cap.update(cap_p[chunk], cap_t[chunk])
                gt.update(cap_p[chunk], cap_t[chunk])
            result = {name: {k: float(v) for k, v in m.compute().items()}
                      for name, m in (("det", det), ("cap", cap), ("gt", gt))}
            with open(os.path.join(out_dir, f"{split}-rank{rank}.json"), "w") as handle:
                json.dump(result, handle)
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_results_equal_one_process(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    det_p, det_t, cap_p, cap_t = _data()
    one_process = GTBoxCaptioning(scorers=SCORERS)
    one_process.update(cap_p, cap_t)
    expected = {group: {k: float(v) for k, v in values.items()} for group, values in (
        ("det", nuscenes_detection(det_p, det_t)), ("cap", dense_captioning(cap_p, cap_t, scorers=SCORERS)),
        ("gt", one_process.compute()))}
    assert expected["det"]["mAP"] > 0 and expected["cap"]["CIDEr@0.5"] > 0 and expected["gt"]["GT-CIDEr"] > 0
    for split, rank in ((split, rank) for split in SPLITS for rank in range(2)):
        got = json.loads((tmp_path / f"{split}-rank{rank}.json").read_text())
        for group in ("det", "cap", "gt"):
            assert set(got[group]) == set(expected[group])
            for key, value in expected[group].items():
                if math.isnan(value):
                    assert got[group][key] is None or math.isnan(got[group][key])
                else:
                    assert got[group][key] == pytest.approx(value, abs=1e-9), (split, rank, group, key)
