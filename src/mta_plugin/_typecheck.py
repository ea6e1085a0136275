"""Whether a config value is of its field's type hint: the one type check of configs (MTA sections and commands).

Used by :mod:`mta_plugin.config` (every key of an ``mta`` section against its dataclass field) and by
:mod:`mta_plugin.cli._validate` (the command schemas, the ``_target_`` signatures). No torch.
"""

from __future__ import annotations

import inspect
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any

from mta_plugin.errors import MTAConfigError


def check_value(key: str, value: Any, hint: Any) -> None:
    """Raise :class:`MTAConfigError` naming ``key`` when ``value`` is not of the type hint ``hint``.

    Example:
        >>> check_value("seed", 3, int)
        >>> try:
        ...     check_value("seed", "3", int)
        ... except MTAConfigError as err:
        ...     print(str(err).split(". HINT")[0])
        Expected `seed` to be int, got '3' (str)
    """
    if accepts(value, hint) is False:
        raise MTAConfigError(
            f"Expected `{key}` to be {describe(hint)}, got {value!r} ({type(value).__name__}). "
            f"HINT: on the command line, `{key}=<value>`; quote strings that look like numbers."
        )


def accepts(value: Any, hint: Any) -> bool | None:
    """True/False when ``hint`` is simple enough to decide, None (accepted) otherwise."""
    if hint is Any or hint is inspect.Parameter.empty:
        return None
    origin = typing.get_origin(hint)
    if origin is typing.Union or origin is types.UnionType:
        answers = [accepts(value, h) for h in typing.get_args(hint)]
        return True if any(a is not False for a in answers) else False
    if origin is typing.Literal:
        return value in typing.get_args(hint)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (list, tuple, Sequence, typing.Sequence) or hint in (list, tuple):
        if not isinstance(value, list | tuple):
            return False
        item = typing.get_args(hint)[:1] if origin in (list, Sequence, typing.Sequence) else ()
        return all(accepts(v, item[0]) is not False for v in value) if item else True
    if origin in (dict, Mapping, typing.Mapping) or hint in (dict,):
        return isinstance(value, Mapping)
    if isinstance(hint, type) and value is not None and isinstance(value, hint):
        return True
    return None


def describe(hint: Any) -> str:
    """``hint`` in words: ``int or null``, ``one of 'val', 'test'``."""
    origin = typing.get_origin(hint)
    if origin is typing.Union or origin is types.UnionType:
        return " or ".join(describe(h) for h in typing.get_args(hint))
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    if hint is type(None):
        return "null"
    return getattr(hint, "__name__", str(hint))
