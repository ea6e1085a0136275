"""Export the bare model: hooks and heads removed, restored afterwards.

Every function here works on any ``nn.Module`` (a LightningModule included).
When no MTA controller is attached they simply export the model as it is.

* :func:`detached` — context manager for users who export by hand.
* :func:`inference_state_dict` — the state_dict without any MTA key; it loads
  with ``strict=True`` into the bare model.
* :func:`export_program` — ``torch.export.export`` of the bare model.
* :func:`export_onnx` — ONNX file of the bare model, written atomically.
* :func:`graph_signature` / :func:`compare_to_bare` — the proof: graph nodes,
  state_dict keys and shapes, parameter count and outputs against the bare model.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mta_plugin.core import get_mta


@contextmanager
def detached(model: nn.Module) -> Iterator[nn.Module]:
    """Yield ``model`` with MTA's hooks and heads removed; restore them on exit (also on error).

    Example:
        >>> net = nn.Linear(2, 2)
        >>> with detached(net) as bare:
        ...     bare is net
        True
    """
    mta = get_mta(model)
    ctx = mta.detached() if mta is not None else nullcontext(model)
    with ctx:
        yield model


def inference_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The model's state_dict without the MTA heads (tensors are copies, safe to save)."""
    with detached(model):
        return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _normalise_args(args: Any) -> tuple:
    return args if isinstance(args, tuple) else (args,)


def export_program(
    model: nn.Module, args: Any, kwargs: Mapping[str, Any] | None = None, strict: bool = False
) -> torch.export.ExportedProgram:
    """``torch.export.export`` of the bare model in eval mode (training mode is restored)."""
    with detached(model), _eval_mode(model):
        return torch.export.export(model, _normalise_args(args), dict(kwargs or {}), strict=strict)


def export_onnx(model: nn.Module, path: str | os.PathLike, args: Any, **onnx_kwargs: Any) -> Path:
    """Export the bare model to ONNX at ``path``; the file appears only when complete.

    Uses ``torch.onnx.export`` (needs the ``onnx`` package; the dynamo exporter
    also needs ``onnxscript``). Extra keyword arguments go to ``torch.onnx.export``.
    """
    from mta_plugin._fileio import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp, detached(model), _eval_mode(model):
        torch.onnx.export(model, _normalise_args(args), str(tmp), **onnx_kwargs)
    return path


@contextmanager
def _eval_mode(model: nn.Module) -> Iterator[None]:
    was_training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(was_training)


def graph_signature(program: torch.export.ExportedProgram) -> list[tuple[str, str]]:
    """``[(node.op, str(node.target))]`` of an exported program: what "same graph" means here."""
    return [(n.op, str(n.target)) for n in program.graph.nodes]


@dataclass
class ExportReport:
    """Outcome of :func:`compare_to_bare`."""

    graph_identical: bool
    state_dict_identical: bool
    num_parameters: int
    bare_num_parameters: int
    max_abs_diff: float
    outputs_bitwise_equal: bool

    @property
    def ok(self) -> bool:
        return (
            self.graph_identical
            and self.state_dict_identical
            and self.num_parameters == self.bare_num_parameters
            and self.outputs_bitwise_equal
        )

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ok": self.ok}


def _flatten(value: Any) -> list[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        return [value]
    if isinstance(value, Mapping):
        return [t for k in sorted(value) for t in _flatten(value[k])]
    if isinstance(value, tuple | list):
        return [t for v in value for t in _flatten(v)]
    if hasattr(value, "to_tuple"):
        return _flatten(value.to_tuple())
    return []


def compare_to_bare(model: nn.Module, bare: nn.Module, args: Any, strict: bool = False) -> ExportReport:
    """Export ``model`` through MTA's path and ``bare`` directly; compare everything that must match.

    ``bare`` is the user's model without MTA and with the same weights, e.g. a
    fresh instance loaded with :func:`inference_state_dict` ``(model)``.
    """
    args = _normalise_args(args)
    program = export_program(model, args, strict=strict)
    bare_program = export_program(bare, args, strict=strict)
    with detached(model):
        sd, bare_sd = model.state_dict(), bare.state_dict()
        n_params = sum(p.numel() for p in model.parameters())
        sd_same = list(sd) == list(bare_sd) and all(
            sd[k].shape == bare_sd[k].shape and sd[k].dtype == bare_sd[k].dtype for k in sd
        )
    with torch.no_grad():
        out = _flatten(program.module()(*args))
        ref = _flatten(bare_program.module()(*args))
    same_len = len(out) == len(ref) and len(out) > 0
    diffs = [(a.float() - b.float()).abs().max().item() if a.numel() else 0.0 for a, b in zip(out, ref)]
    bitwise = same_len and all(a.shape == b.shape and torch.equal(a, b) for a, b in zip(out, ref))
    return ExportReport(
        graph_identical=graph_signature(program) == graph_signature(bare_program),
        state_dict_identical=sd_same,
        num_parameters=n_params,
        bare_num_parameters=sum(p.numel() for p in bare.parameters()),
        max_abs_diff=max(diffs) if (same_len and diffs) else float("inf"),
        outputs_bitwise_equal=bitwise,
    )
