"""Output selectors: pick the tensor a head needs out of whatever a module returns.

A selector is a short string written as Python indexing applied to the module's
output, for example ``"[0]"`` (tuple element), ``"['all_cls_scores'][-1]"`` (dict
key, then last decoder layer), ``".logits"`` (attribute of a Hugging Face
``ModelOutput``), ``"[:, 0]"`` (token 0 of a batch-first tensor) or a chain of
these. It is parsed with :mod:`ast` once, when the tap is created, and only
attribute access, subscripts with constants, slices and ``Ellipsis`` are
accepted: nothing is ever evaluated.
"""

from __future__ import annotations

import ast
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from mta_plugin.errors import TapError

_Key = Any  # int | str | slice | tuple[...] | Ellipsis


@dataclass(frozen=True)
class _Step:
    kind: str  # "attr" or "item"
    key: _Key

    def describe(self) -> str:
        return f".{self.key}" if self.kind == "attr" else f"[{_fmt_key(self.key)}]"


def _fmt_key(key: _Key) -> str:
    if isinstance(key, tuple):
        return ", ".join(_fmt_key(k) for k in key)
    if isinstance(key, slice):
        parts = ["" if v is None else str(v) for v in (key.start, key.stop, key.step)]
        return ":".join(parts[:2]) if key.step is None else ":".join(parts)
    if key is Ellipsis:
        return "..."
    return repr(key)


def _literal(node: ast.AST, selector: str) -> _Key:
    if isinstance(node, ast.Constant) and (node.value is Ellipsis or isinstance(node.value, int | str)):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant):
        if isinstance(node.operand.value, int):
            return -node.operand.value
    if isinstance(node, ast.Slice):
        bounds = [None if b is None else _literal(b, selector) for b in (node.lower, node.upper, node.step)]
        if not all(b is None or isinstance(b, int) for b in bounds):
            raise TapError(f"Expected integer slice bounds in selector `{selector}`")
        return slice(*bounds)
    if isinstance(node, ast.Tuple):
        return tuple(_literal(e, selector) for e in node.elts)
    raise TapError(
        f"Expected selector `{selector}` to use only constants, slices and attribute names, "
        f"got `{ast.unparse(node)}`"
    )


class Selector:
    """A parsed output selector.

    Example:
        >>> import torch
        >>> sel = Selector("['logits'][:, 0]")
        >>> sel({"logits": torch.arange(6).view(2, 3)})
        tensor([0, 3])
        >>> Selector("").steps
        ()
    """

    def __init__(self, text: str | None) -> None:
        self.text = (text or "").strip()
        self.steps: tuple[_Step, ...] = self._parse(self.text)

    @staticmethod
    def _parse(text: str) -> tuple[_Step, ...]:
        if not text:
            return ()
        if text[0] not in ".[":
            raise TapError(f"Expected selector `{text}` to start with `.` or `[`")
        try:
            tree = ast.parse("_out" + text, mode="eval").body
        except SyntaxError as err:
            raise TapError(f"Expected a valid selector, got `{text}` ({err.msg})") from None
        steps: list[_Step] = []
        node = tree
        while not (isinstance(node, ast.Name) and node.id == "_out"):
            if isinstance(node, ast.Attribute):
                steps.append(_Step("attr", node.attr))
                node = node.value
            elif isinstance(node, ast.Subscript):
                steps.append(_Step("item", _literal(node.slice, text)))
                node = node.value
            else:
                raise TapError(
                    f"Expected selector `{text}` to be a chain of `.name` and `[...]`, "
                    f"got `{ast.unparse(node)}`"
                )
        return tuple(reversed(steps))

    def __call__(self, output: Any, where: str = "module") -> Any:
        """Apply the selector to ``output``; ``where`` names the module for error messages."""
        value = output
        for i, step in enumerate(self.steps):
            done = "".join(s.describe() for s in self.steps[:i]) or "<output>"
            try:
                if step.kind == "attr":
                    value = getattr(value, step.key)
                elif isinstance(value, Mapping) or isinstance(step.key, str):
                    value = value[step.key]
                else:
                    value = value[step.key]
            except (AttributeError, KeyError, IndexError, TypeError) as err:
                raise TapError(
                    f"Selector `{self.text}` does not fit the output of `{where}`: "
                    f"`{done}` is {describe_value(value)}, cannot apply `{step.describe()}` ({err})"
                ) from None
        return value

    def __repr__(self) -> str:
        return f"Selector({self.text!r})"


def describe_value(value: Any, depth: int = 0) -> str:
    """A short human description of a module output (type, shapes, keys) for error messages."""
    import torch

    if isinstance(value, torch.Tensor):
        return f"Tensor{tuple(value.shape)}"
    if depth >= 2:
        return type(value).__name__
    if isinstance(value, Mapping):
        inner = ", ".join(f"{k!r}: {describe_value(v, depth + 1)}" for k, v in list(value.items())[:8])
        return f"{type(value).__name__}{{{inner}}}"
    if isinstance(value, tuple | list):
        inner = ", ".join(describe_value(v, depth + 1) for v in value[:8])
        return f"{type(value).__name__}[{inner}]"
    return type(value).__name__
