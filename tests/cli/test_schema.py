"""One schema per config: the dataclasses, the YAML files and the validation agree.

* every composed command config has exactly the schema's keys, and the schema's defaults where no file sets one;
* no YAML file restates a default of the schema (the top-level files, ``conf/mta/default.yaml``);
* the validation refuses, for every value field of every schema (``mta`` sections included), a value of the
  wrong type and an unknown key in every block, naming the key; it accepts every composed default config.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any

import pytest
import yaml
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from mta_plugin.cli._validate import KNOWN_TOP_LEVEL, SCALARS, validate_config
from mta_plugin.conf.schema import COMMANDS, schema_node
from mta_plugin.config import MTAConfig, default_mta_node, registered_sections
from mta_plugin.errors import MTAConfigError

CONF = Path(__file__).resolve().parents[2] / "src" / "mta_plugin" / "conf"
NEEDS_CHECKPOINT = ("eval", "export")


def _compose(name: str, overrides: list[str] | None = None):
    extra = ["paths.output_dir=unused"] + (["checkpoint=x.ckpt"] if name in NEEDS_CHECKPOINT else [])
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        return compose(name, overrides=extra + (overrides or []))


def _leaves(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for key, value in node.items():
            out.update(_leaves(value, f"{prefix}{key}."))
        return out
    return {prefix.rstrip("."): node}


@pytest.mark.parametrize("name", list(COMMANDS))
def test_the_composed_config_has_the_schema_keys_and_defaults(name):
    cfg = OmegaConf.to_container(_compose(name), resolve=False)
    assert set(cfg) == {f.name for f in dataclasses.fields(COMMANDS[name])} == KNOWN_TOP_LEVEL[name]
    if name == "train":  # its experiment (demo) and scale set their own values
        return
    for key, value in schema_node(COMMANDS[name]).items():
        assert cfg[key] == ("x.ckpt" if key == "checkpoint" else value), key


def _file_values(path: Path) -> dict[str, Any]:
    data = yaml.safe_load(path.read_text()) or {}
    data.pop("defaults", None)
    return _leaves(data)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_no_top_level_file_restates_a_default_of_its_schema(name):
    defaults = _leaves(schema_node(COMMANDS[name]))
    restated = {k: v for k, v in _file_values(CONF / f"{name}.yaml").items() if k in defaults and defaults[k] == v}
    assert restated == {}
    assert f"- {name}_schema" in (CONF / f"{name}.yaml").read_text()


def test_the_mta_group_restates_no_dataclass_default():
    defaults = _leaves(default_mta_node())
    values = _file_values(CONF / "mta" / "default.yaml")
    restated = {k: v for k, v in values.items() if k in defaults and defaults[k] == v}
    assert restated == {}
    # what is left: the reference stack's taps and the text targets (differing from the dataclass defaults)
    assert {k.split(".")[0] for k in values} == {"text_cache_dir", "text_encoder", "bla", "dca"}
    assert all(k.split(".")[1].endswith("tap") for k in values if k.startswith(("bla.", "dca.")))


def test_the_composed_mta_block_is_the_dataclass_defaults_plus_the_file():
    composed = _leaves(OmegaConf.to_container(_compose("train", ["~experiment"]).mta, resolve=False))
    given = _file_values(CONF / "mta" / "default.yaml")
    for key, value in _leaves(default_mta_node()).items():
        if key == "seed":  # train.yaml: the run's seed
            assert composed[key] == "${seed}"
        elif not any(key == k or key.startswith(k + ".") or k.startswith(key + ".") for k in given):
            assert composed[key] == value, key
    assert {k: composed[k] for k in given} == given


@pytest.mark.parametrize("name", list(COMMANDS))
def test_the_default_config_of_every_command_validates(name):
    validate_config(_compose(name), name)


def _wrong_value(hint: Any) -> Any | None:
    """A value the hint refuses, or None where the hint takes anything."""
    if hint is Any:
        return None
    args = set(typing.get_args(hint)) or {hint}
    if typing.get_origin(hint) is typing.Literal:
        return "no-such-choice"
    if {bool, int, float, str} & args or any(typing.get_origin(a) is typing.Literal for a in args):
        return [1] if str in args else "not-a-number"
    if list in args or any(typing.get_origin(a) is list for a in args) or typing.get_origin(hint) is list:
        return "not-a-list"
    return None


def _scalar_cases() -> list[tuple[str, str, Any]]:
    cases = []
    for name, scalars in SCALARS.items():
        for key, hint in scalars.items():
            wrong = _wrong_value(hint)
            if wrong is not None and key != "task_name":
                cases.append((name, key, wrong))
    return cases


@pytest.mark.parametrize(("name", "key", "wrong"), _scalar_cases())
def test_a_wrong_type_is_refused_for_every_field_of_every_command(name, key, wrong):
    cfg = _compose(name)
    OmegaConf.update(cfg, key, wrong, force_add=True)
    with pytest.raises(MTAConfigError, match=rf"`{key}`"):
        validate_config(cfg, name)


def _section_cases() -> list[tuple[str, str, Any]]:
    from mta_plugin.config import MonitorConfig

    kinds = [("", MTAConfig), ("monitor.", MonitorConfig), *((f"{n}.", k) for n, k in registered_sections().items())]
    cases = []
    for prefix, kind in kinds:
        hints = typing.get_type_hints(kind)
        for f in dataclasses.fields(kind):
            wrong = _wrong_value(hints[f.name])
            if wrong is not None and not f.metadata.get("section") and not dataclasses.is_dataclass(hints[f.name]):
                cases.append((prefix, f.name, wrong))
    return cases


@pytest.mark.parametrize(("prefix", "key", "wrong"), _section_cases())
def test_a_wrong_type_is_refused_for_every_mta_field(prefix, key, wrong):
    cfg = _compose("train")
    OmegaConf.update(cfg, f"mta.{prefix}{key}", wrong, force_add=True)
    with pytest.raises(MTAConfigError, match=rf"`mta.{prefix}{key}`"):
        validate_config(cfg, "train")


@pytest.mark.parametrize("block", ["", "evaluate.", "export.", "mta.", "mta.bla.", "mta.dca.", "mta.monitor."])
def test_an_unknown_key_is_refused_in_every_block(block):
    cfg = _compose("train")
    OmegaConf.update(cfg, f"{block}no_such_key", 1, force_add=True)
    with pytest.raises(MTAConfigError, match="no_such_key"):
        validate_config(cfg, "train")
