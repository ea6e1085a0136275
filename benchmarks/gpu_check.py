"""The GPU check: one command, one JSON. What has to hold on a CUDA device, and MTA's cost measured there.

    PYTHONPATH=src python benchmarks/gpu_check.py --out gpu_check.json       # on a machine with a CUDA GPU
    PYTHONPATH=src python benchmarks/gpu_check.py --device cpu --tiny --compile-backend aot_eager \
        --sections environment precision_bf16 precision_fp16 export overhead compile   # the CPU path (tests)

Sections, in order (each one's figures and an ``ok`` verdict go into the JSON as soon as it ends, so a run cut
short keeps what it finished; a section that raises records its error and the next one runs):

1. ``environment``: torch, CUDA, the device's name and capability, transformers and peft.
2. ``pytest_gpu``: ``pytest -m gpu tests/gpu`` (the tests marked ``gpu``; demo sizes) and its outcome per test.
3. ``precision_bf16``, ``precision_fp16``: training steps of the reference stack with MTA attached at the paper
   preset under ``torch.autocast`` (bf16; fp16 with a ``GradScaler``, as Lightning's ``bf16-mixed`` and
   ``16-mixed``): every loss finite, the heads' parameters and losses fp32 while the caption logits they read are
   bf16 / fp16 (``mta_plugin/heads/_precision.py``), and with λ1 = λ2 = 0 the stack's weights after the steps
   equal the bare stack's (the same steps with MTA detached; a second bare run gives the device's own
   run-to-run difference, deterministic algorithms on).
4. ``export``: ``compare_to_bare`` on the device after training: the exported graph identical to the bare
   model's, outputs bitwise equal.
5. ``overhead``: training steps MTA on vs off (the same model detached), interleaved, at the paper preset with
   the word-level vocabulary, V = 32,000 and V = 128,256: CUDA-event time per step and the CUDA allocator's
   peak (the step's peak above what was resident, plus each mode's resident parameters and AdamW state).
6. ``compile``: ``torch.compile`` (inductor) of the stack's training forward with MTA attached, two steps
   against eager; and attaching MTA to an already compiled model, which MTA refuses (``MTAError``).

A section does not start when the time spent plus its estimate (:data:`ESTIMATED_SECONDS`, guesses for an H100:
nothing has run on a GPU yet) would pass ``--budget`` (default 450 s, so the whole run stays under 8 minutes);
the JSON says which were skipped, and ``--sections`` runs them in a second call.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # deterministic cuBLAS (before CUDA starts)

import torch  # noqa: E402

HERE = Path(__file__).resolve().parent
try:  # imported from the repository root (the tests: `benchmarks` is a package)
    from benchmarks._ledger import parameter_bytes
    from benchmarks.bench_mta_overhead import MTA_CONFIG, make_batch, resize_vocabulary
except ModuleNotFoundError:  # run as a script: its folder is sys.path[0]
    from _ledger import parameter_bytes
    from bench_mta_overhead import MTA_CONFIG, make_batch, resize_vocabulary

from mta_plugin import MTA, compare_to_bare  # noqa: E402
from mta_plugin.reference import build_reference_stack  # noqa: E402

ROOT = HERE.parent
PRECISIONS = {"bf16": torch.bfloat16, "fp16": torch.float16}
DEVICE_COMMAND = (
    'PYTHONUNBUFFERED=1 PYTHONPATH=src python benchmarks/gpu_check.py --out "$OUT/gpu_check.json" '
    '> "$OUT/gpu_check.log" 2>&1; tail -n 40 "$OUT/gpu_check.log"'
)
"""What to give the device tool's ``run`` (from the repository root, ``timeout_s`` 540): the JSON and the log
come back from ``$OUT`` (docs/performance.md)."""


# ---------------------------------------------------------------- building and stepping
def build(preset: str, device: str, vocab: int | None = None, image_size: tuple[int, int] = (320, 180),
          weights: tuple[float, float] | None = None) -> tuple[torch.nn.Module, MTA, dict[str, Any]]:
    """The reference stack (``preset``, LM vocabulary ``vocab``) with MTA attached, and one batch, on ``device``.

    ``weights`` = (λ1, λ2) overrides the config's loss weights (the λ = 0 check).
    """
    torch.manual_seed(0)
    batch = make_batch(1, 20, image_size, device)
    corpus = [c for caps in batch["gt_captions"] for c in caps]
    model = build_reference_stack(preset, caption_corpus=corpus)
    if vocab:
        resize_vocabulary(model, vocab, "adapter")
    model = model.to(device)
    config = json.loads(json.dumps(MTA_CONFIG))
    if weights is not None:
        config["bla"]["weight"], config["dca"]["weight"] = weights
    mta = MTA.attach(model, config, probe=lambda: model.forward_train(batch))
    mta.text(corpus)  # BLA's targets cached, as with `mta.text_cache_dir`
    model.train()
    return model, mta, batch


def optimizer(model: torch.nn.Module) -> torch.optim.Optimizer:
    return torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)


def train_step(model: torch.nn.Module, mta: MTA, batch: dict[str, Any], opt: torch.optim.Optimizer,
               with_mta: bool, dtype: torch.dtype | None = None,
               scaler: torch.amp.GradScaler | None = None) -> dict[str, Any]:
    """One training step (MTA on: attached and computed; off: the same model detached); what it produced."""
    device = next(model.parameters()).device
    opt.zero_grad(set_to_none=True)
    autocast = torch.autocast(device.type, dtype=dtype) if dtype is not None else contextlib.nullcontext()
    found: dict[str, Any] = {}
    with mta.step() if with_mta else mta.detached():
        with autocast:
            out = model.forward_train(batch)
            loss = 10 * out.losses["loss_det"] + out.losses["loss_lm"]
            found["task"] = float(loss.detach())
            found["logits_dtype"] = str(out.llm_output.logits.dtype).replace("torch.", "")
            if with_mta:
                t = out.caption_targets
                result = mta.compute(captions=t["captions"], query_index=t["query_index"],
                                     caption_mask=t["caption_mask"], valid=t["valid"])
                found.update({name: float(term.detach()) for name, term in result.terms.items()})
                found["head_loss_dtypes"] = {n: str(v.dtype).replace("torch.", "") for n, v in result.terms.items()}
                loss = loss + result.loss
        del out
        (scaler.scale(loss) if scaler is not None else loss).backward()
    if scaler is not None:
        scaler.step(opt)
        scaler.update()
        found["grad_scale"] = float(scaler.get_scale())
    else:
        opt.step()
    return found


def _sync(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


# ---------------------------------------------------------------- checks
IMAGE_SIZE = (320, 180)
"""Camera images of the checks (``--tiny``: 160x90): the size ``bench_mta_overhead.py`` times."""
STEPS = {"lambda_zero": 2, "warmup": 4}
"""Steps of each λ = 0 run and warm-up steps before timing (``--tiny``: 1 and 2)."""


def check_precision(preset: str, device: str, precision: str, steps: int = 2) -> dict[str, Any]:
    """Mixed-precision steps with MTA: finite losses, fp32 heads, and λ = 0 equal to the bare steps."""
    dtype = PRECISIONS[precision]
    model, mta, batch = build(preset, device, image_size=IMAGE_SIZE)
    opt = optimizer(model)
    scaler = torch.amp.GradScaler(torch.device(device).type) if precision == "fp16" else None
    losses = [train_step(model, mta, batch, opt, True, dtype, scaler) for _ in range(steps)]
    finite = all(math.isfinite(v) for step in losses for k, v in step.items() if isinstance(v, float))
    head_dtypes = sorted({str(p.dtype).replace("torch.", "") for p in mta.heads.parameters()})
    grads_finite = all(torch.isfinite(p.grad).all().item() for p in mta.heads.parameters() if p.grad is not None)
    zero = lambda_zero(preset, device, dtype, STEPS["lambda_zero"])
    loss_dtypes = sorted({d for step in losses for d in step.get("head_loss_dtypes", {}).values()})
    result = {
        "preset": preset, "precision": precision, "steps": losses, "losses_finite": finite,
        "head_grads_finite": grads_finite, "head_param_dtypes": head_dtypes, "head_loss_dtypes": loss_dtypes,
        "logits_dtype": losses[-1]["logits_dtype"], "lambda_zero": zero,
    }
    result["ok"] = bool(
        finite and grads_finite and head_dtypes == ["float32"] and loss_dtypes == ["float32"]
        and result["logits_dtype"] == str(dtype).replace("torch.", "") and zero["ok"]
    )
    return result


def lambda_zero(preset: str, device: str, dtype: torch.dtype | None, steps: int = 2) -> dict[str, Any]:
    """The stack's weights after ``steps`` steps with MTA at λ1 = λ2 = 0 vs the same steps bare (twice)."""
    model, mta, batch = build(preset, device, image_size=IMAGE_SIZE, weights=(0.0, 0.0))
    with mta.detached():
        start = copy.deepcopy(model.state_dict())
    heads = copy.deepcopy(mta.heads.state_dict())
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        finals = {}
        for run, with_mta in (("bare", False), ("mta_lambda_0", True), ("bare_again", False)):
            with mta.detached():
                model.load_state_dict(start)
            mta.heads.load_state_dict(heads)
            opt = optimizer(model)
            scaler = torch.amp.GradScaler(torch.device(device).type) if dtype == torch.float16 else None
            torch.manual_seed(1)
            for _ in range(steps):
                train_step(model, mta, batch, opt, with_mta, dtype, scaler)
            with mta.detached():
                finals[run] = {k: v.detach().clone() for k, v in model.state_dict().items()}
    finally:
        torch.use_deterministic_algorithms(deterministic)
    mta_diff, mta_equal = _difference(finals["mta_lambda_0"], finals["bare"])
    rerun_diff, rerun_equal = _difference(finals["bare_again"], finals["bare"])
    return {
        "max_abs_diff_vs_bare": mta_diff, "bitwise_equal": mta_equal,
        "bare_rerun_max_abs_diff": rerun_diff, "bare_rerun_bitwise_equal": rerun_equal,
        # equal, or no further from the bare run than the bare run is from itself on this device
        "ok": mta_equal or (mta_diff <= rerun_diff),
    }


def _difference(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> tuple[float, bool]:
    diffs = [(x.double() - b[k].double()).abs().max().item() for k, x in a.items() if x.is_floating_point()
             and x.numel()]
    return max(diffs, default=0.0), all(torch.equal(x, b[k]) for k, x in a.items())


def check_export(preset: str, device: str) -> dict[str, Any]:
    """After two training steps with MTA: ``compare_to_bare`` on the device (graph, state_dict, outputs)."""
    model, mta, batch = build(preset, device, image_size=IMAGE_SIZE)
    opt = optimizer(model)
    for _ in range(2):
        train_step(model, mta, batch, opt, True)
    with mta.detached():
        bare = copy.deepcopy(model)
    model.eval(), bare.eval()
    inputs = (batch["images"][:1], batch["intrinsics"][:1], batch["cam2ego"][:1])
    report = compare_to_bare(model, bare, inputs)
    out = report.as_dict() if hasattr(report, "as_dict") else dict(report.__dict__)
    out = {k: v for k, v in out.items() if isinstance(v, (bool, int, float, str, type(None)))}
    out["ok"] = bool(report.ok and report.graph_identical and report.outputs_bitwise_equal)
    return out


def measure_overhead(preset: str, device: str, vocab: int | None, reps: int) -> dict[str, Any]:
    """Training steps MTA on vs off, interleaved: time per step and peak memory (CUDA: events and allocator)."""
    model, mta, batch = build(preset, device, vocab, image_size=IMAGE_SIZE)
    opt = optimizer(model)
    cuda = torch.device(device).type == "cuda"
    for i in range(STEPS["warmup"]):  # warm-up: kernels chosen, optimizer state made
        train_step(model, mta, batch, opt, i % 2 == 1)
    times: dict[bool, list[float]] = {False: [], True: []}
    peaks: dict[bool, list[int]] = {False: [], True: []}
    for rep in range(reps):
        for mode in ((False, True) if rep % 2 == 0 else (True, False)):
            _sync(device)
            if cuda:
                rest = torch.cuda.memory_allocated()
                torch.cuda.reset_peak_memory_stats()
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                train_step(model, mta, batch, opt, mode)
                end.record()
                torch.cuda.synchronize()
                times[mode].append(start.elapsed_time(end) / 1e3)
                peaks[mode].append(torch.cuda.max_memory_allocated() - rest)
            else:
                t0 = time.process_time()
                train_step(model, mta, batch, opt, mode)
                times[mode].append(time.process_time() - t0)
    heads = parameter_bytes(mta.heads.parameters())
    with mta.detached():
        stack = parameter_bytes(model.parameters())
        buffers = sum(b.numel() * b.element_size() for b in model.buffers())
    resident_off = stack["params"] + stack["adamw"] + buffers
    resident_on = resident_off + heads["params"] + heads["adamw"]
    out = {
        "preset": preset, "vocab": vocab or len(model.tokenizer), "reps": reps,
        "timer": "cuda events" if cuda else "process CPU time",
        "step_s_off": statistics.median(times[False]), "step_s_on": statistics.median(times[True]),
        "time_ratio_paired": _paired(times[True], times[False]),
        "resident_bytes_off": resident_off, "resident_bytes_on": resident_on,
    }
    if cuda:
        peak_off, peak_on = max(peaks[False]), max(peaks[True])
        out.update(step_peak_bytes_off=peak_off, step_peak_bytes_on=peak_on,
                   peak_bytes_off=resident_off + peak_off, peak_bytes_on=resident_on + peak_on,
                   peak_ratio_on_off=(resident_on + peak_on) / (resident_off + peak_off))
    out["ok"] = all(math.isfinite(t) and t > 0 for t in times[True] + times[False])
    return out


def _paired(num: list[float], den: list[float]) -> dict[str, float]:
    """Median and quartiles of the per-repetition ratios ``num / den`` (each pair ran back to back)."""
    ratios = sorted(a / b for a, b in zip(num, den))
    q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else [ratios[0]] * 3
    return {"median": statistics.median(ratios), "q1": q[0], "q3": q[2], "n": len(ratios)}


def check_compile(preset: str, device: str, backend: str = "inductor", steps: int = 2) -> dict[str, Any]:
    """``torch.compile`` of the training forward with MTA attached vs eager; and MTA's refusal to attach later."""
    from mta_plugin.errors import MTAError

    model, mta, batch = build(preset, device, image_size=IMAGE_SIZE)
    with mta.detached():
        start = copy.deepcopy(model.state_dict())
    heads = copy.deepcopy(mta.heads.state_dict())
    runs: dict[str, list[dict[str, Any]]] = {}
    compiled = torch.compile(model.forward_train, backend=backend)
    for run in ("eager", "compiled"):
        with mta.detached():
            model.load_state_dict(start)
        mta.heads.load_state_dict(heads)
        opt = optimizer(model)
        original = model.forward_train
        if run == "compiled":
            model.forward_train = compiled  # what train_step calls
        t0 = time.perf_counter()
        try:
            torch.manual_seed(1)
            runs[run] = [train_step(model, mta, batch, opt, True) for _ in range(steps)]
        finally:
            model.forward_train = original
        runs[run + "_seconds"] = time.perf_counter() - t0  # type: ignore[assignment]
    worst = max(abs(c[k] - e[k]) / max(abs(e[k]), 1e-12) for e, c in zip(runs["eager"], runs["compiled"])
                for k in ("task", "bla", "dca"))
    refused = None
    fresh = build_reference_stack(preset, caption_corpus=[c for caps in batch["gt_captions"] for c in caps])
    fresh = fresh.to(device)
    fresh.compile(backend=backend)
    try:
        MTA.attach(fresh, MTA_CONFIG, probe=lambda: fresh.forward_train(batch))
    except MTAError as err:
        refused = str(err).splitlines()[0]
    return {
        "backend": backend, "eager": runs["eager"], "compiled": runs["compiled"],
        "compiled_seconds": runs["compiled_seconds"], "eager_seconds": runs["eager_seconds"],
        "max_rel_loss_diff": worst, "taps_fired_in_compiled": all("dca" in s and "bla" in s for s in runs["compiled"]),
        "attach_after_compile_refused": refused,
        "ok": bool(worst <= 1e-3 and refused is not None and all("dca" in s for s in runs["compiled"])),
    }


def run_pytest_gpu(timeout: float) -> dict[str, Any]:
    """``pytest -m gpu tests/gpu`` in a subprocess; the outcome of each test from its JUnit XML."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "-m", "gpu", str(ROOT / "tests" / "gpu"), "-p", "no:cacheprovider",
               f"--junitxml={report}"]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        tests = {}
        if report.exists():
            for case in ET.parse(report).getroot().iter("testcase"):
                outcome = "passed"
                for child in case:
                    if child.tag in ("failure", "error", "skipped"):
                        outcome = child.tag if child.tag != "failure" else "failed"
                        tests[case.get("name")] = {"outcome": outcome, "message": (child.get("message") or "")[:400]}
                        break
                else:
                    tests[case.get("name")] = {"outcome": outcome}
    tail = (proc.stdout + proc.stderr).strip().splitlines()[-3:]
    return {"returncode": proc.returncode, "tests": tests, "tail": tail,
            "ok": proc.returncode == 0 and any(t["outcome"] == "passed" for t in tests.values())}


def environment(device: str) -> dict[str, Any]:
    info: dict[str, Any] = {"torch": torch.__version__, "python": sys.version.split()[0], "device": device,
                            "cuda_available": torch.cuda.is_available()}
    for name in ("transformers", "peft", "lightning"):
        try:
            info[name] = __import__(name).__version__
        except Exception as err:  # noqa: BLE001 - recorded, not fatal
            info[name] = f"not importable: {err}"
    if torch.device(device).type == "cuda":
        info.update(name=torch.cuda.get_device_name(), capability=list(torch.cuda.get_device_capability()),
                    bf16_supported=torch.cuda.is_bf16_supported(), cuda=torch.version.cuda,
                    memory_bytes=torch.cuda.get_device_properties(0).total_memory)
    info["ok"] = True
    return info


# ---------------------------------------------------------------- running
class Report:
    """The JSON being written: each section as it ends (``ok``, ``seconds``, its figures or its error)."""

    def __init__(self, path: Path, budget: float, argv: list[str]) -> None:
        self.path, self.budget, self.started = path, budget, time.perf_counter()
        self.data: dict[str, Any] = {"argv": argv, "sections": {}}
        self.write()

    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def section(self, name: str, fn: Callable[[], dict[str, Any]]) -> None:
        estimate = ESTIMATED_SECONDS.get(name, 0.0)
        if self.elapsed() + estimate > self.budget:
            self.data["sections"][name] = {
                "ok": False,
                "skipped": f"{self.elapsed():.0f} s spent + its estimate {estimate:.0f} s > the budget of "
                           f"{self.budget:.0f} s; run it with --sections {name}",
            }
            self.write()
            print(f"{name:>16}: skipped (time budget)", flush=True)
            return
        t0 = time.perf_counter()
        try:
            result = fn()
        except Exception as err:  # noqa: BLE001 - one section's failure must not lose the others
            result = {"ok": False, "error": f"{type(err).__name__}: {err}"[:2000],
                      "traceback": traceback.format_exc()[-4000:]}
        result["seconds"] = time.perf_counter() - t0
        self.data["sections"][name] = result
        self.write()
        print(f"{name:>16}: {'ok' if result.get('ok') else 'NOT OK'} ({result['seconds']:.1f} s)"
              + (f"  {result['error'][:300]}" if "error" in result else ""), flush=True)

    def write(self) -> None:
        self.data["elapsed_s"] = self.elapsed()
        self.data["ok"] = bool(self.data["sections"]) and all(s.get("ok") for s in self.data["sections"].values())
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=2, default=str))
        tmp.replace(self.path)


SECTIONS = ("environment", "pytest_gpu", "precision_bf16", "precision_fp16", "export", "overhead", "compile")
ESTIMATED_SECONDS = {"pytest_gpu": 150.0, "precision_bf16": 45.0, "precision_fp16": 45.0, "export": 30.0,
                     "overhead": 90.0, "compile": 180.0}
"""Guessed seconds of each section on an H100 (nothing has run on a GPU yet): what the budget plans with."""


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the sections (module docstring) and write the JSON; returns what it wrote."""
    global IMAGE_SIZE, STEPS
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", default=os.path.join(os.environ.get("OUT", "."), "gpu_check.json"))
    parser.add_argument("--tiny", action="store_true",
                        help="the CPU path: demo preset, 160x90 images, 2 pairs, the word-level vocabulary only")
    parser.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    parser.add_argument("--compile-backend", default="inductor")
    parser.add_argument("--reps", type=int, default=None, help="interleaved on/off pairs per vocabulary")
    parser.add_argument("--budget", type=float, default=450.0,
                        help="seconds: a section whose estimate would end past it does not start")
    args = parser.parse_args(argv)
    preset = "demo" if args.tiny else "paper"
    IMAGE_SIZE = (160, 90) if args.tiny else (320, 180)
    STEPS = {"lambda_zero": 1, "warmup": 2} if args.tiny else {"lambda_zero": 2, "warmup": 4}
    reps = args.reps or (2 if args.tiny else 20)
    vocabs = [None] if args.tiny else [None, 32_000, 128_256]
    report = Report(Path(args.out), args.budget, sys.argv[1:] if argv is None else argv)
    wanted = set(args.sections)

    def overhead() -> dict[str, Any]:
        rows = [measure_overhead(preset, args.device, v, reps) for v in vocabs]
        return {"rows": rows, "ok": all(r["ok"] for r in rows)}

    runs: dict[str, Callable[[], dict[str, Any]]] = {
        "environment": lambda: environment(args.device),
        "pytest_gpu": lambda: run_pytest_gpu(timeout=max(60.0, args.budget / 2)),
        "precision_bf16": lambda: check_precision(preset, args.device, "bf16"),
        "precision_fp16": lambda: check_precision(preset, args.device, "fp16"),
        "export": lambda: check_export(preset, args.device),
        "overhead": overhead,
        "compile": lambda: check_compile(preset, args.device, args.compile_backend),
    }
    for name in SECTIONS:
        if name in wanted:
            report.section(name, runs[name])
    print(f"wrote {args.out} ({'all ok' if report.data['ok'] else 'NOT all ok'}, {report.elapsed():.0f} s)")
    return report.data


if __name__ == "__main__":
    main()
