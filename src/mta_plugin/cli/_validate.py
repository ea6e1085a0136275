"""Check a composed config before any work starts: known keys only, values of the types their consumer takes.

Hydra refuses an override of a key that does not exist, but ``+key=value`` adds any key, and nothing checks a
value's type until the object it configures is built, deep inside Lightning or the data generator. These checks
run first and name the key at fault: ``+ckpt_pth=...`` (a typo of ``ckpt_path``) or ``trainer.max_epochs=abc``
stop the command in its first second instead of being ignored or failing after the dataset was written.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from omegaconf import DictConfig, OmegaConf

from mta_plugin.errors import MTAConfigError

# The top-level keys of each command's config (what its yaml and its defaults list compose to).
KNOWN_TOP_LEVEL: dict[str, frozenset[str]] = {
    "train": frozenset({"task_name", "seed", "torch_threads", "ckpt_path", "loss_weights", "optimizer",
                        "warm_text_cache", "evaluate", "export", "mta", "model", "data", "trainer", "logger",
                        "callbacks", "paths", "stages", "skip_completed"}),
    "eval": frozenset({"task_name", "checkpoint", "split", "meteor", "mode", "bev_samples", "gt_box_captions",
                       "gt_box_max_objects", "coherence", "allow_pickle", "data", "paths"}),
    "export": frozenset({"task_name", "checkpoint", "onnx", "torch_export", "allow_pickle", "data", "paths"}),
    "inspect": frozenset({"task_name", "depth", "filter", "loss_weights", "optimizer", "model", "data", "paths"}),
    "cache_text": frozenset({"task_name", "splits", "batch_size", "chunk_size", "exact", "progress", "mta", "data",
                             "paths"}),
}

# Values the commands themselves read: dotted key -> accepted type (a type hint).
SCALARS: dict[str, dict[str, Any]] = {
    "train": {"seed": int, "torch_threads": int | None, "ckpt_path": str | None, "warm_text_cache": bool,
              "skip_completed": bool,
              "evaluate.after_fit": bool,
              "evaluate.split": typing.Literal["val", "test"], "evaluate.bev_samples": int,
              "evaluate.gt_box_captions": bool, "evaluate.gt_box_max_objects": int | None,
              "export.enabled": bool, "export.onnx": bool, "export.torch_export": bool},
    "eval": {"checkpoint": str, "split": typing.Literal["val", "test"], "meteor": bool,
             "mode": typing.Literal["paper", "tod3cap_compat"] | None, "bev_samples": int, "gt_box_captions": bool,
             "gt_box_max_objects": int | None, "coherence": bool, "allow_pickle": bool},
    "export": {"checkpoint": str, "onnx": bool, "torch_export": bool, "allow_pickle": bool},
    "inspect": {"depth": int | None, "filter": str | None},
    "cache_text": {"splits": list[str], "batch_size": int, "chunk_size": int, "exact": bool, "progress": bool},
}

# Integer values that must be positive when set (a 0 would only fail at the evaluation after training).
POSITIVE_OR_NULL = {"train": ("torch_threads", "evaluate.gt_box_max_objects"), "eval": ("gt_box_max_objects",)}

# Blocks whose sub-keys are all listed in SCALARS (an added sub-key is a typo).
CLOSED_BLOCKS = {"train": ("evaluate", "export")}

# Nodes built with hydra's instantiate: their keys must be arguments of `_target_`, of the declared types.
TARGET_NODES = {"train": ("trainer", "data", "model", "logger"), "eval": ("data",), "export": ("data",),
                "inspect": ("data", "model"), "cache_text": ("data",)}

# Arguments mta-train passes itself; a config value for them would be overwritten.
PASSED_BY_COMMAND = {"trainer": {"callbacks", "logger"}, "model": {"tokenizer", "class_frequencies"}}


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
    for block in CLOSED_BLOCKS.get(name, ()):
        known = {k.split(".", 1)[1] for k in SCALARS[name] if k.startswith(block + ".")}
        _check_known(plain.get(block, {}).keys(), known, block + ".")
    for key, hint in SCALARS[name].items():
        found, value = _select(plain, key)
        if found:
            _check_value(key, value, hint)
    for key in POSITIVE_OR_NULL.get(name, ()):
        found, value = _select(plain, key)
        if found and value is not None and value < 1:
            raise MTAConfigError(f"Expected `{key}` to be a positive int or null, got {value!r}. HINT: {key}=null "
                                 "takes every object")
    for key in TARGET_NODES.get(name, ()):
        node = plain.get(key)
        if isinstance(node, Mapping) and "_target_" in node:
            check_target_node(node, key, skip=PASSED_BY_COMMAND.get(key, set()))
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


def _check_value(key: str, value: Any, hint: Any) -> None:
    if _accepts(value, hint) is False:
        raise MTAConfigError(
            f"Expected `{key}` to be {_describe(hint)}, got {value!r} ({type(value).__name__}). "
            f"HINT: on the command line, `{key}=<value>`; quote strings that look like numbers."
        )


def _accepts(value: Any, hint: Any) -> bool | None:
    """True/False when ``hint`` is simple enough to decide, None (accepted) otherwise."""
    if hint is Any or hint is inspect.Parameter.empty:
        return None
    origin = typing.get_origin(hint)
    if origin is typing.Union or origin is types.UnionType:
        answers = [_accepts(value, h) for h in typing.get_args(hint)]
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
        return isinstance(value, list | tuple)
    if origin in (dict, Mapping, typing.Mapping) or hint in (dict,):
        return isinstance(value, Mapping)
    if isinstance(hint, type) and value is not None and isinstance(value, hint):
        return True
    return None


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin is typing.Union or origin is types.UnionType:
        return " or ".join(_describe(h) for h in typing.get_args(hint))
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    if hint is type(None):
        return "null"
    return getattr(hint, "__name__", str(hint))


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


def _select(plain: Mapping[str, Any], key: str) -> tuple[bool, Any]:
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
