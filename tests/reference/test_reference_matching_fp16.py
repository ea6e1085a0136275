"""The Hungarian assignment under fp16 autocast: the cost is computed in fp32, as BEVFormer's loss (``force_fp32``).

Found by the GPU check's CPU path (``benchmarks/gpu_check.py``): in fp16 the focal cost's ``eps`` (1e-12) is 0
and a saturated sigmoid is exactly 0 or 1, so ``log`` gave -inf and the matcher refused the cost.
"""

from __future__ import annotations

import torch

from mta_plugin.boxes import encode_boxes
from mta_plugin.reference import assign_queries


def test_fp16_outputs_with_saturated_scores_are_matched_as_their_fp32_values() -> None:
    gt = torch.tensor([[10.0, 0, 0, 2, 4, 1.5, 0, 0, 0], [-5.0, 5, 0, 1, 1, 1, 1.0, 0, 0]])
    codes = encode_boxes(gt)
    g = torch.Generator().manual_seed(0)
    preds = (codes[torch.tensor([0, 1, 0, 1, 0, 1])] + torch.randn(6, 10, generator=g)).half()
    logits = (torch.randn(6, 10, generator=g) * 12).half()  # |x| up to ~30: sigmoid is 0 or 1 in fp16
    logits[0, 0], logits[3, 8] = -30.0, 30.0
    labels = torch.tensor([0, 8])
    assert (torch.sigmoid(logits) == 0).any() and (torch.sigmoid(logits) == 1).any()
    with torch.autocast("cpu", dtype=torch.float16):  # as in a `16-mixed` training step
        got = assign_queries(logits, preds, codes.half(), labels)
    want = assign_queries(logits.float(), preds.float(), codes.half().float(), labels)
    assert got.query_index.tolist() == want.query_index.tolist()
    assert got.gt_index.tolist() == want.gt_index.tolist() == [0, 1]
