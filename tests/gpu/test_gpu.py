"""What has to hold on a CUDA device (marked ``gpu``, skipped without one; ``benchmarks/gpu_check.py`` runs them).

Demo sizes, so that they take seconds; the GPU check runs the same functions at the paper preset. On a machine
without CUDA their code runs through the GPU check's CPU path (``tests/benchmarks/test_gpu_check_cpu.py``).
Nothing here has run on a GPU yet (``docs/performance.md``).
"""

from __future__ import annotations

import pytest
import torch

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_mixed_precision_steps_are_finite_with_fp32_heads_and_lambda_zero_is_the_bare_step(precision: str) -> None:
    import gpu_check

    result = gpu_check.check_precision("demo", "cuda", precision)
    assert result["losses_finite"] and result["head_grads_finite"], result["steps"]
    assert result["head_param_dtypes"] == ["float32"] and result["head_loss_dtypes"] == ["float32"]
    assert result["logits_dtype"] == {"bf16": "bfloat16", "fp16": "float16"}[precision]
    assert result["lambda_zero"]["ok"], result["lambda_zero"]


def test_export_on_cuda_is_the_bare_models_graph_with_bitwise_equal_outputs() -> None:
    import gpu_check

    result = gpu_check.check_export("demo", "cuda")
    assert result["graph_identical"] and result["outputs_bitwise_equal"] and result["ok"], result


def test_inductor_compile_with_mta_attached_trains_like_eager_and_a_late_attach_is_refused() -> None:
    import gpu_check

    result = gpu_check.check_compile("demo", "cuda", "inductor")
    assert result["taps_fired_in_compiled"], result["compiled"]
    assert result["max_rel_loss_diff"] <= 1e-3, (result["eager"], result["compiled"])
    assert result["attach_after_compile_refused"], result


def test_the_overhead_is_measured_with_cuda_events_and_the_allocator() -> None:
    import gpu_check

    result = gpu_check.measure_overhead("demo", "cuda", None, reps=2)
    assert result["timer"] == "cuda events" and result["step_s_on"] > 0 and result["step_s_off"] > 0
    assert result["peak_bytes_on"] > result["peak_bytes_off"] > 0  # the heads are resident only with MTA
