"""Export the bare model: hooks and heads removed, restored afterwards.

Every function here works on any ``nn.Module`` (a LightningModule included).
When no MTA controller is attached they simply export the model as it is.

* :func:`detached` — context manager for users who export by hand.
* :func:`inference_state_dict` — the state_dict without any MTA key; it loads
  with ``strict=True`` into the bare model.
* :func:`export_program` — ``torch.export.export`` of the bare model.
* :func:`export_onnx` — ONNX file of the bare model, written atomically.
* :func:`graph_signature` / :func:`compare_to_bare` — the proof: graph nodes,
  state_dict keys, shapes and values, parameter count and outputs against the bare model.
"""

from __future__ import annotations

import dataclasses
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
    """Outcome of :func:`compare_to_bare`: booleans for the verdict, and where the first difference is.

    ``graph_difference``, ``state_dict_difference`` and ``output_difference`` are
    ``None`` when that part is identical, else one sentence naming the first
    differing graph node (both sides), state_dict key or output leaf (its path in
    the output pytree, e.g. ``out.boxes[1]``). :attr:`summary` is the short human
    version of the whole report.
    """

    graph_identical: bool
    state_dict_identical: bool
    num_parameters: int
    bare_num_parameters: int
    max_abs_diff: float
    outputs_bitwise_equal: bool
    graph_difference: str | None = None
    state_dict_difference: str | None = None
    output_difference: str | None = None
    num_graph_nodes: int = 0
    num_output_tensors: int = 0
    # "export": the exported graphs compared node by node; "eager": torch.export could not trace the model, so the
    # proof is the module tree, the state_dict values and the eager outputs (see compare_to_bare)
    proof: str = "export"
    export_error: str | None = None
    module_tree_clean: bool = True
    module_tree_difference: str | None = None
    # exported program vs the bare model run eagerly, same inputs (None where no export exists)
    export_vs_eager_max_abs_diff: float | None = None

    @property
    def ok(self) -> bool:
        same = (
            self.state_dict_identical
            and self.num_parameters == self.bare_num_parameters
            and self.outputs_bitwise_equal
            and self.module_tree_clean
        )
        return same and (self.graph_identical or self.proof == "eager")

    @property
    def summary(self) -> str:
        """One line: what is identical, or each part that differs with its first difference."""
        if self.ok and self.proof == "eager":
            return (
                f"identical to the bare model (eager proof; torch.export failed: {self.export_error}): no MTA module "
                f"or hook left, state_dict keys, shapes and values, {self.num_parameters:,} parameters, "
                f"{self.num_output_tensors} eager output tensor(s) bitwise equal"
            )
        if self.ok:
            return (
                f"identical to the bare model: {self.num_graph_nodes} graph nodes, state_dict keys, shapes and "
                f"values, {self.num_parameters:,} parameters, {self.num_output_tensors} output tensor(s) bitwise "
                "equal"
            )
        parts = [d for d in (self.graph_difference, self.state_dict_difference, self.output_difference,
                             self.module_tree_difference) if d]
        if self.num_parameters != self.bare_num_parameters:
            parts.append(f"{self.num_parameters:,} parameters vs {self.bare_num_parameters:,} in the bare model")
        return "differs from the bare model: " + "; ".join(parts)

    def __str__(self) -> str:
        return self.summary

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ok": self.ok, "summary": self.summary}


_SCALAR = (type(None), bool, int, float, complex, str, torch.dtype, torch.device)


def flatten_outputs(value: Any, path: str = "out") -> tuple[list[tuple[str, Any]], list[tuple[str, str]]]:
    """Leaves ``[(path, value)]`` and containers ``[(path, type name)]`` of an output pytree.

    Walks tensors, numbers, strings and ``None`` (leaves) inside tuples, lists,
    mappings (Hugging Face ``ModelOutput`` included), dataclasses and NamedTuples,
    nested. Paths read like Python: ``out[0]``, ``out['boxes']``, ``out.logits``.
    Anything else is a leaf too, so that it is compared (by ``==``) instead of dropped.

    Example:
        >>> leaves, _ = flatten_outputs({"a": (torch.zeros(1), None)})
        >>> [p for p, _ in leaves]
        ["out['a'][0]", "out['a'][1]"]
    """
    leaves: list[tuple[str, Any]] = []
    containers: list[tuple[str, str]] = []
    _walk(value, path, leaves, containers)
    return leaves, containers


def _walk(value: Any, path: str, leaves: list, containers: list) -> None:
    if isinstance(value, (torch.Tensor, *_SCALAR)):
        leaves.append((path, value))
        return
    items = _children(value, path)
    if items is None:
        leaves.append((path, value))
        return
    containers.append((path, type(value).__qualname__))
    for child_path, child in items:
        _walk(child, child_path, leaves, containers)


def _children(value: Any, path: str) -> list[tuple[str, Any]] | None:
    if hasattr(value, "to_tuple") and isinstance(value, Mapping):  # Hugging Face ModelOutput
        return [(f"{path}.{k}", v) for k, v in value.items()]
    if isinstance(value, Mapping):
        return [(f"{path}[{k!r}]", v) for k, v in value.items()]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return [(f"{path}.{f.name}", getattr(value, f.name)) for f in dataclasses.fields(value)]
    if isinstance(value, tuple) and hasattr(value, "_fields"):  # NamedTuple
        return [(f"{path}.{name}", v) for name, v in zip(value._fields, value)]
    if isinstance(value, tuple | list):
        return [(f"{path}[{i}]", v) for i, v in enumerate(value)]
    return None


def compare_outputs(out: Any, ref: Any) -> tuple[bool, float, str | None, int]:
    """Compare two output pytrees leaf by leaf.

    Returns ``(bitwise_equal, max_abs_diff, first_difference, num_tensors)``;
    ``max_abs_diff`` is ``inf`` when the structures or shapes differ, and a pytree
    without any tensor never counts as equal (there would be nothing to prove).
    """
    leaves, kinds = flatten_outputs(out)
    ref_leaves, ref_kinds = flatten_outputs(ref)
    structure = _first_mismatch(kinds, ref_kinds, "container") or _first_mismatch(
        [(p, _kind(v)) for p, v in leaves], [(p, _kind(v)) for p, v in ref_leaves], "leaf"
    )
    tensors = [(p, a, b) for (p, a), (_, b) in zip(leaves, ref_leaves) if isinstance(a, torch.Tensor)]
    if structure is not None:
        return False, float("inf"), structure, len(tensors)
    if not tensors:
        return False, float("inf"), "the outputs contain no tensor to compare", 0
    first, worst = None, 0.0
    for (path, a), (_, b) in zip(leaves, ref_leaves):
        diff = _leaf_difference(a, b)
        if diff is None:
            continue
        message, amount = diff
        first = first or f"output `{path}`: {message}"
        worst = max(worst, amount)
    return first is None, worst, first, len(tensors)


def _kind(value: Any) -> str:
    return "Tensor" if isinstance(value, torch.Tensor) else type(value).__qualname__


def _first_mismatch(mine: list[tuple[str, str]], bare: list[tuple[str, str]], what: str) -> str | None:
    for (path, kind), (bare_path, bare_kind) in zip(mine, bare):
        if path != bare_path:
            return f"output {what} `{path}` in the model vs `{bare_path}` in the bare model"
        if kind != bare_kind:
            return f"output `{path}` is a {kind} in the model vs a {bare_kind} in the bare model"
    if len(mine) != len(bare):
        longer, side = (mine, "model") if len(mine) > len(bare) else (bare, "bare model")
        return (f"{len(mine)} output {what}(s) in the model vs {len(bare)} in the bare model "
                f"(first extra in the {side}: `{longer[min(len(mine), len(bare))][0]}`)")
    return None


def _leaf_difference(a: Any, b: Any) -> tuple[str, float] | None:
    """``None`` when two leaves are bitwise equal, else (what differs, max abs difference)."""
    if not isinstance(a, torch.Tensor):
        return None if a == b else (f"{a!r} vs {b!r}", float("inf"))
    if a.shape != b.shape or a.dtype != b.dtype:
        return f"{a.dtype} {tuple(a.shape)} vs {b.dtype} {tuple(b.shape)}", float("inf")
    if torch.equal(a, b):
        return None
    amount = (a.double() - b.double()).abs().max().item() if a.is_floating_point() or a.is_complex() else float(
        (a.long() - b.long()).abs().max().item()
    )
    return f"max abs difference {amount:.6g}", amount


def _graph_difference(program: torch.export.ExportedProgram, bare: torch.export.ExportedProgram) -> str | None:
    nodes, bare_nodes = list(program.graph.nodes), list(bare.graph.nodes)
    for i, (a, b) in enumerate(zip(nodes, bare_nodes)):
        if (a.op, str(a.target)) != (b.op, str(b.target)):
            hint = ""
            if a.op == b.op == "placeholder" and str(a.target).startswith("args_"):
                hint = (
                    " HINT: the model's `forward` takes `*args` (e.g. a composed LightningModule inheriting "
                    "`forward` from `LightningModule`); define `forward` with the bare model's signature."
                )
            return (
                f"graph node #{i}: `{a.op} {a.target}` in the model vs `{b.op} {b.target}` in the bare model.{hint}"
            )
    if len(nodes) != len(bare_nodes):
        longer = nodes if len(nodes) > len(bare_nodes) else bare_nodes
        extra = longer[min(len(nodes), len(bare_nodes))]
        return (f"{len(nodes)} graph nodes in the model vs {len(bare_nodes)} in the bare model "
                f"(first extra: `{extra.op} {extra.target}`)")
    return None


def _state_dict_difference(sd: Mapping[str, torch.Tensor], bare_sd: Mapping[str, torch.Tensor]) -> str | None:
    keys, bare_keys = list(sd), list(bare_sd)
    for i, (k, b) in enumerate(zip(keys, bare_keys)):
        if k != b:
            return f"state_dict key #{i}: `{k}` in the model vs `{b}` in the bare model"
        if sd[k].shape != bare_sd[k].shape or sd[k].dtype != bare_sd[k].dtype:
            return (f"state_dict `{k}`: {sd[k].dtype} {tuple(sd[k].shape)} in the model vs "
                    f"{bare_sd[k].dtype} {tuple(bare_sd[k].shape)} in the bare model")
    if len(keys) != len(bare_keys):
        longer = keys if len(keys) > len(bare_keys) else bare_keys
        return (f"{len(keys)} state_dict keys in the model vs {len(bare_keys)} in the bare model "
                f"(first extra: `{longer[min(len(keys), len(bare_keys))]}`)")
    return None


def compare_to_bare(
    model: nn.Module,
    bare: nn.Module,
    args: Any,
    strict: bool = False,
    program: torch.export.ExportedProgram | None = None,
) -> ExportReport:
    """Export ``model`` through MTA's path and ``bare`` directly; compare everything that must match.

    ``bare`` is the user's model without MTA and with the same weights, e.g. a
    fresh instance loaded with :func:`inference_state_dict` ``(model)``. Outputs may
    be any pytree (tensors in tuples, lists, dicts, dataclasses, NamedTuples, Hugging
    Face ``ModelOutput``s, nested); the report names the first difference of each part.

    The state_dict is compared by value on every path: each parameter and buffer of the detached model
    equals the bare model's bit for bit (a weight changed outside the inference graph's outputs, e.g. in a
    tapped captioner block, leaves the outputs equal but not the model), and so do the tensors the exported
    program carries (``program.state_dict`` and ``program.constants``).

    Many BEV stacks cannot be traced by ``torch.export`` (a grid sized from a tensor's
    values, Python control flow on data). Then the report holds the **eager proof**
    (``proof == "eager"``, ``export_error`` = the first line of torch's error, never
    raised): the detached model's module tree holds no MTA module and no more forward
    hooks than the bare model's; state_dict keys, shapes *and values* are equal; the
    eager outputs (eval mode, no grad) are bitwise equal. Where the export works,
    ``export_vs_eager_max_abs_diff`` says how far the exported program's outputs are
    from the bare model run eagerly (a compiled graph may round differently; the
    bitwise claim is between the two exports).

    Args:
        model: the model with MTA attached (or not).
        bare: the model built without MTA, same weights.
        args: example positional inputs (a tuple, or one tensor).
        strict: passed to ``torch.export.export``.
        program: ``export_program(model, args)`` if already made (it is not exported again).
    """
    args = _normalise_args(args)
    try:
        if program is None:
            program = export_program(model, args, strict=strict)
        bare_program = export_program(bare, args, strict=strict)
    except Exception as err:  # torch.export's errors have many types (UserError, GuardOnDataDependentSymNode, ...)
        return _eager_proof(model, bare, args, _error_headline(err))
    with detached(model):
        sd, bare_sd = model.state_dict(), bare.state_dict()
        n_params = sum(p.numel() for p in model.parameters())
        tree_diff = _module_tree_difference(model, bare)
    with torch.no_grad():
        exported = program.module()(*args)
        bitwise, max_diff, output_diff, num_tensors = compare_outputs(exported, bare_program.module()(*args))
        with _eval_mode(bare):
            eager = bare(*args)
        _, eager_diff, _, _ = compare_outputs(exported, eager)
    graph_diff = _graph_difference(program, bare_program)
    sd_diff = (_state_dict_difference(sd, bare_sd) or _state_dict_value_difference(sd, bare_sd)
               or _program_tensor_difference(program, bare_program))
    return ExportReport(
        graph_identical=graph_diff is None,
        state_dict_identical=sd_diff is None,
        num_parameters=n_params,
        bare_num_parameters=sum(p.numel() for p in bare.parameters()),
        max_abs_diff=max_diff,
        outputs_bitwise_equal=bitwise,
        graph_difference=graph_diff,
        state_dict_difference=sd_diff,
        output_difference=output_diff,
        num_graph_nodes=len(program.graph.nodes),
        num_output_tensors=num_tensors,
        module_tree_clean=tree_diff is None,
        module_tree_difference=tree_diff,
        export_vs_eager_max_abs_diff=eager_diff,
    )


def _eager_proof(model: nn.Module, bare: nn.Module, args: tuple, error: str) -> ExportReport:
    """The report when ``torch.export`` cannot trace: module tree, state_dict values, eager outputs."""
    with detached(model):
        sd, bare_sd = model.state_dict(), bare.state_dict()
        n_params = sum(p.numel() for p in model.parameters())
        tree_diff = _module_tree_difference(model, bare)
        sd_diff = _state_dict_difference(sd, bare_sd) or _state_dict_value_difference(sd, bare_sd)
        with torch.no_grad(), _eval_mode(model), _eval_mode(bare):
            bitwise, max_diff, output_diff, num_tensors = compare_outputs(model(*args), bare(*args))
    return ExportReport(
        graph_identical=False,
        state_dict_identical=sd_diff is None,
        num_parameters=n_params,
        bare_num_parameters=sum(p.numel() for p in bare.parameters()),
        max_abs_diff=max_diff,
        outputs_bitwise_equal=bitwise,
        graph_difference=f"not compared: torch.export failed ({error})",
        state_dict_difference=sd_diff,
        output_difference=output_diff,
        num_output_tensors=num_tensors,
        proof="eager",
        export_error=error,
        module_tree_clean=tree_diff is None,
        module_tree_difference=tree_diff,
    )


def _error_headline(err: BaseException) -> str:
    """``"<ErrorType>: <first line of its message>"``."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}".rstrip(": ")


def _module_tree_difference(model: nn.Module, bare: nn.Module) -> str | None:
    """None when the (detached) model holds no MTA module and no MTA forward hook; else where the first one is."""
    from mta_plugin.core import MTAHeads
    from mta_plugin.taps import Tap

    for name, module in model.named_modules():
        if isinstance(module, MTAHeads):
            return f"MTA heads left in the module tree at `{name or '<root>'}`"
        hooks = [*module._forward_hooks.values(), *module._forward_pre_hooks.values()]
        if any(isinstance(getattr(hook, "__self__", None), Tap) for hook in hooks):
            return f"an MTA forward hook left on `{name or '<root>'}`"
    return None


def _state_dict_value_difference(sd: Mapping[str, torch.Tensor], bare_sd: Mapping[str, torch.Tensor],
                                 where: str = "state_dict") -> str | None:
    """None when every tensor of ``sd`` equals (``torch.equal``) the one of the same key in ``bare_sd``."""
    for key, value in sd.items():
        other = bare_sd.get(key)
        if not isinstance(value, torch.Tensor) or not isinstance(other, torch.Tensor):
            continue  # keys and kinds are compared by _state_dict_difference / the program's graph
        if value.shape != other.shape or value.dtype != other.dtype or not torch.equal(value, other):
            return f"{where} `{key}`: values differ from the bare model's"
    return None


def _program_tensor_difference(program: torch.export.ExportedProgram,
                               bare: torch.export.ExportedProgram) -> str | None:
    """The first tensor the exported program carries (parameters, buffers, constants) that differs from the bare
    program's, by key and value; None when all are equal."""
    for where, mine, theirs in (("exported state_dict", program.state_dict, bare.state_dict),
                                ("exported constant", program.constants, bare.constants)):
        missing = sorted(set(mine) ^ set(theirs))
        if missing:
            return f"{where} `{missing[0]}` is in one program only"
        diff = _state_dict_value_difference(mine, theirs, where)
        if diff:
            return diff
    return None
