"""Check a composed config before any work starts: known keys only, values of the types their consumer takes.

Hydra refuses an override of a key that does not exist, but ``+key=value`` adds any key, and nothing checks a
value's type until the object it configures is built, deep inside Lightning or the data generator. These checks
run first and name the key at fault: ``+ckpt_pth=...`` (a typo of ``ckpt_path``) or ``trainer.max_epochs=abc``
stop the command in its first second instead of being ignored or failing after the dataset was written.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import inspect
import typing
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from omegaconf import DictConfig, OmegaConf

from mta_plugin._typecheck import check_value as _check_value
from mta_plugin.conf.schema import COMMANDS
from mta_plugin.errors import MTAConfigError


def _fields(schema: type, prefix: str = "") -> dict[str, tuple[dataclasses.Field, Any]]:
    """Every value field of ``schema`` with its type hint by dotted key, nested dataclasses flattened
    (``evaluate.split``); the group fields (composed by a config group) left out."""
    hints = typing.get_type_hints(schema)
    found: dict[str, tuple[dataclasses.Field, Any]] = {}
    for f in dataclasses.fields(schema):
        if dataclasses.is_dataclass(hints[f.name]):
            found.update(_fields(hints[f.name], f"{prefix}{f.name}."))
        elif not f.metadata.get("group"):
            found[prefix + f.name] = (f, hints[f.name])
    return found


def _tables(schema: type) -> dict[str, Any]:
    fields, hints, values = dataclasses.fields(schema), typing.get_type_hints(schema), _fields(schema)
    return {
        "known": frozenset(f.name for f in fields),
        "scalars": {key: hint for key, (_, hint) in values.items()},
        "positive": tuple(key for key, (f, _) in values.items() if f.metadata.get("positive")),
        "closed": tuple(f.name for f in fields if dataclasses.is_dataclass(hints[f.name])),
        "targets": tuple(f.name for f in fields if f.metadata.get("instantiated")),
        "passed": {f.name: set(f.metadata["passed"]) for f in fields if f.metadata.get("passed")},
    }


# Derived from the schemas (mta_plugin.conf.schema), never written by hand: the keys of each command's config,
# the types of its values, the ints that must be positive when set (a 0 would only fail at the evaluation after
# training), the blocks whose keys are all known (the nested dataclasses), the nodes built with hydra's
# instantiate (their keys are arguments of `_target_`, of the declared types) and the arguments the command
# passes to them itself.
_TABLES = {name: _tables(schema) for name, schema in COMMANDS.items()}
KNOWN_TOP_LEVEL: dict[str, frozenset[str]] = {name: t["known"] for name, t in _TABLES.items()}
SCALARS: dict[str, dict[str, Any]] = {name: t["scalars"] for name, t in _TABLES.items()}
POSITIVE_OR_NULL: dict[str, tuple[str, ...]] = {name: t["positive"] for name, t in _TABLES.items()}
CLOSED_BLOCKS: dict[str, tuple[str, ...]] = {name: t["closed"] for name, t in _TABLES.items()}
TARGET_NODES: dict[str, tuple[str, ...]] = {name: t["targets"] for name, t in _TABLES.items()}
PASSED_BY_COMMAND: dict[str, dict[str, set[str]]] = {name: t["passed"] for name, t in _TABLES.items()}


def validate_config(cfg: DictConfig, name: str) -> dict[str, Any]:
    """Check ``cfg`` (the composed config of command ``name``) and return it as plain, resolved containers.

    Raises:
        MTAConfigError: naming the first unknown key or wrongly typed value, with a HINT.
    """
    plain = _resolved(cfg)
    if plain.get("checkpoint") == "???":
        raise MTAConfigError(
            "Expected `checkpoint` to name a checkpoint file, got none. "
            "HINT: checkpoint=outputs/demo/<run>/checkpoints/last.ckpt (or inference.ckpt)"
        )
    _check_known(plain.keys(), KNOWN_TOP_LEVEL[name], "")
    for block in CLOSED_BLOCKS[name]:
        known = {k.split(".", 1)[1] for k in SCALARS[name] if k.startswith(block + ".")}
        _check_known(plain.get(block, {}).keys(), known, block + ".")
    for key, hint in SCALARS[name].items():
        found, value = dotted_get(plain, key)
        if found:
            _check_value(key, value, hint)
    for key in POSITIVE_OR_NULL[name]:
        found, value = dotted_get(plain, key)
        if found and value is not None and value < 1:
            raise MTAConfigError(f"Expected `{key}` to be a positive int or null, got {value!r}. HINT: {key}=null "
                                 "takes every object")
    import_modules(plain.get("imports") or [])
    for key in TARGET_NODES[name]:
        node = plain.get(key)
        if isinstance(node, Mapping) and "_target_" in node:
            check_target_node(node, key, skip=PASSED_BY_COMMAND[name].get(key, set()))
    callbacks = plain.get("callbacks")
    if isinstance(callbacks, Mapping):
        for cb_name, node in callbacks.items():
            _check_callback(node, f"callbacks.{cb_name}")
    if isinstance(plain.get("data"), Mapping):
        _check_generator(plain["data"])
    if "mta" in plain:
        _check_mta(plain["mta"])
    return plain


def check_target_node(node: Mapping[str, Any], key: str, skip: Iterable[str] = ()) -> None:
    """Every key of ``node`` must be an argument of ``node['_target_']``, with a value of its annotated type.

    Keys in ``skip`` (values the command passes itself) are not type-checked, but they too must be arguments of
    the target: ``model.tokenizer`` is the reference module's, not every LightningModule's.
    """
    target = _import_target(node["_target_"], f"{key}._target_")
    signature, hints = _signature(target)
    if signature is None:
        return
    params = signature.parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    for arg, value in node.items():
        if arg.startswith("_") or (arg in skip and arg in params):  # a passed argument the target lacks is unknown
            continue
        if arg not in params:
            if takes_any:
                continue
            _unknown(f"{key}.{arg}", arg, [p for p in params if p != "self"], f"an argument of `{node['_target_']}`")
        if arg in hints:
            _check_value(f"{key}.{arg}", value, hints[arg])


def _check_callback(node: Any, key: str) -> None:
    if node is None:  # `callbacks.x=null` switches a callback off
        return
    if not isinstance(node, Mapping) or "_target_" not in node:
        raise MTAConfigError(
            f"Expected `{key}` to be a node with a `_target_` (the callback's class), got {node!r}. "
            f"HINT: +{key}._target_=lightning.pytorch.callbacks.LearningRateMonitor"
        )
    check_target_node(node, key)


def _check_generator(data: Mapping[str, Any]) -> None:
    generate = data.get("generate_if_missing")
    if generate is None:
        return
    if not isinstance(generate, Mapping):
        raise MTAConfigError(f"Expected `data.generate_if_missing` to be a mapping or null, got {generate!r}")
    from mta_plugin.data.synthetic import generate_synthetic_dataset

    signature, hints = _signature(generate_synthetic_dataset)
    assert signature is not None
    fixed = {"root", "version", "captions_file", "splits_file", "image_size", "overwrite"}
    allowed = [p for p in signature.parameters if p not in fixed]
    for arg, value in generate.items():
        if arg not in allowed:
            _unknown(f"data.generate_if_missing.{arg}", arg, allowed, "a setting of the synthetic generator")
        if arg in hints:
            _check_value(f"data.generate_if_missing.{arg}", value, hints[arg])


def _check_mta(mta: Any) -> None:
    from mta_plugin.config import MTAConfig

    MTAConfig.from_dict(mta)


def _check_known(keys: Iterable[str], known: Iterable[str], prefix: str) -> None:
    known = sorted(known)
    for key in keys:
        if key not in known:
            _unknown(prefix + key, key, known, "a key of this command's config")


def _unknown(full_key: str, key: str, known: Sequence[str], what: str) -> None:
    close = difflib.get_close_matches(key, list(known), n=1)
    hint = f"did you mean `{full_key[: len(full_key) - len(key)]}{close[0]}`?" if close else (
        f"the known keys are {', '.join(known)}")
    raise MTAConfigError(f"Expected `{full_key}` to be {what}, got an unknown key. HINT: {hint}")


def _signature(target: Any) -> tuple[inspect.Signature | None, dict[str, Any]]:
    func = target.__init__ if inspect.isclass(target) else target
    try:
        signature = inspect.signature(func)
    except (TypeError, ValueError):
        return None, {}
    try:
        hints = typing.get_type_hints(func)
    except Exception:  # annotations that do not evaluate here: check names only
        hints = {}
    return signature, hints


def _import_target(path: Any, key: str) -> Any:
    if not isinstance(path, str) or "." not in path:
        raise MTAConfigError(f"Expected `{key}` to be a dotted import path, got {path!r}")
    module_name, _, attr = path.rpartition(".")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise MTAConfigError(
            f"Expected `{key}` to name an importable class or function, got {path!r} ({err}). "
            "HINT: is the package that provides it installed?"
        ) from None


def import_modules(names: Sequence[str]) -> None:
    """Import each module of ``imports`` (e.g. one that registers an objective), naming the one that fails."""
    for name in names:
        if not isinstance(name, str) or not all(part.isidentifier() for part in name.split(".")):
            raise MTAConfigError(f"Expected `imports` to list dotted module names, got {name!r}")
        try:
            importlib.import_module(name)
        except Exception as err:  # an ImportError, or the module's own error at import
            raise MTAConfigError(
                f"Expected `imports` to name importable modules, but `{name}` failed: {type(err).__name__}: {err}. "
                "HINT: is its folder on PYTHONPATH (or its package installed)?"
            ) from None


def dotted_get(plain: Mapping[str, Any], key: str) -> tuple[bool, Any]:
    """``(True, value)`` of the dotted ``key`` in nested mappings, or ``(False, None)`` where a part is missing.

    Example:
        >>> dotted_get({"a": {"b": 1}}, "a.b"), dotted_get({"a": {}}, "a.b")
        ((True, 1), (False, None))
    """
    node: Any = plain
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _resolved(cfg: DictConfig) -> dict[str, Any]:
    plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    plain.pop("hydra", None)  # type: ignore[union-attr]
    return plain  # type: ignore[return-value]
