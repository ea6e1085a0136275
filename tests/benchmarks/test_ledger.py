"""``_ledger.StepLedger`` against FLOPs and bytes computed by hand, on the CPU and on the meta device."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from benchmarks._ledger import StepLedger, parameter_bytes, tensor_bytes
from torch import nn

N, A, B, C = 6, 5, 7, 3  # rows, MLP widths
BATCH, HEADS, SEQ, DIM = 2, 4, 9, 8  # attention
CIN, COUT, SIDE, K = 3, 4, 6, 3  # convolution


class Net(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(A, B), nn.Linear(B, C)
        self.conv = nn.Conv2d(CIN, COUT, K, padding=1)

    def mlp(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


def _run(device: str) -> dict:
    torch.manual_seed(0)
    net = Net().to(device)
    x = torch.randn(N, A, device=device)  # no grad: fc1 needs only its weight gradient
    q = torch.randn(BATCH, HEADS, SEQ, DIM, device=device, requires_grad=True)
    image = torch.randn(1, CIN, SIDE, SIDE, device=device)
    with StepLedger(exclude=net.parameters()) as ledger:
        with ledger.region("mlp"):
            y = net.mlp(x)
            ledger.mark(y)
        with ledger.region("attention"):
            o = F.scaled_dot_product_attention(q, q, q)
            ledger.mark(o)
        z = net.conv(image)  # the default region
        ledger.mark(z)
        (y.sum() + o.sum() + z.sum()).backward()
    return ledger.cost()


@pytest.mark.parametrize("device", ["cpu", "meta"])
def test_flops_by_region_and_direction_are_the_hand_counts(device: str) -> None:
    cost = _run(device)
    assert cost["mlp"].forward_flops == 2 * N * A * B + 2 * N * B * C
    # fc1: weight gradient only (its input needs none); fc2: weight and input gradients
    assert cost["mlp"].backward_flops == 2 * N * A * B + 2 * (2 * N * B * C)
    qk = 2 * BATCH * HEADS * SEQ * SEQ * DIM  # one product of [S, d] @ [d, S] per batch and head
    assert cost["attention"].forward_flops == 2 * qk  # QKᵀ and PV
    assert cost["attention"].backward_flops == 4 * qk  # dP, dV, dQ, dK
    conv = 2 * COUT * SIDE * SIDE * CIN * K * K
    assert cost["stack"].forward_flops == conv
    assert cost["stack"].backward_flops == conv  # the weight gradient; the image needs none


@pytest.mark.parametrize("device", ["cpu", "meta"])
def test_saved_bytes_are_the_hand_counts(device: str) -> None:
    cost = _run(device)
    # fc1 saves x (for its weight gradient), GELU its input, fc2 GELU's output; the weights are parameters
    assert cost["mlp"].saved_bytes == 4 * (N * A + N * B + N * B)
    assert cost["mlp"].attention_bytes == 0
    assert cost["attention"].saved_bytes == cost["attention"].attention_bytes > 0
    assert cost["stack"].saved_bytes == 4 * CIN * SIDE * SIDE  # the conv's input


def test_cpu_and_meta_count_the_same() -> None:
    cpu, meta = _run("cpu"), _run("meta")
    assert {k: (v.forward_flops, v.backward_flops, v.saved_bytes) for k, v in cpu.items()} == {
        k: (v.forward_flops, v.backward_flops, v.saved_bytes) for k, v in meta.items()
    }


def test_keep_counts_a_storage_once_and_not_when_it_is_saved_already() -> None:
    w = torch.randn(4, 4, requires_grad=True)
    x = torch.randn(3, 4)
    held = torch.randn(10, 10)
    with StepLedger(exclude=[w]) as ledger:
        y = x @ w  # saves x
        ledger.mark(y)
        assert ledger.keep([held, held[2:], x], "slots") == 400  # a view counts its whole storage; x is saved
        y.sum().backward()
    cost = ledger.cost()
    assert cost["slots"].kept_bytes == 400 and cost["stack"].saved_bytes == 4 * 12


def test_parameter_bytes_counts_training_state_of_what_trains() -> None:
    frozen = nn.Parameter(torch.zeros(10), requires_grad=False)
    trained = nn.Parameter(torch.zeros(5, dtype=torch.float64))
    assert parameter_bytes([frozen, trained]) == {"params": 80, "trainable": 40, "grads": 40, "adamw": 80}
    assert tensor_bytes([trained, trained[:2]]) == 40


@pytest.mark.parametrize("device", ["cpu", "meta"])
def test_peak_bytes_are_the_most_bytes_alive_at_once(device: str) -> None:
    x = torch.randn(1000, device=device)  # made before the ledger: not counted
    w = torch.randn(1000, device=device, requires_grad=True)
    with StepLedger(exclude=[w]) as ledger:
        a = x * 2
        b = a + 1  # a and b: 8000 bytes
        del a
        c = b * 3
        assert ledger.live_bytes == ledger.peak_bytes == 8000
        del b, c
        p = x * w  # 4000 bytes; the product saves x and w, which are not the ledger's
        y = p.sum()  # 4 bytes; its backward needs only p's shape
        del p
        assert ledger.live_bytes == 4
        y.backward()  # the scalar gradient of y (4 bytes) and the gradient of w (4000 bytes, kept as w.grad)
        assert ledger.live_bytes == 4 + 4000 and w.grad is not None
    assert ledger.peak_bytes == 8000
    with StepLedger(exclude=[w]) as ledger:
        w.grad = None
        (x * w).sum().backward()  # the product (4000) is freed once the sum exists: it never meets w.grad
    assert ledger.peak_bytes == 4 + 4 + 4000 and ledger.peak_region == "backward"
