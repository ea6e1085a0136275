"""The config house: what each shared group and each top-level file contributes, and the callbacks group."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf, open_dict

from mta_plugin.cli._validate import KNOWN_TOP_LEVEL

CONF = Path(__file__).resolve().parents[2] / "src" / "mta_plugin" / "conf"
COMMANDS = ["train", "eval", "export", "inspect", "cache_text"]


def _compose(name: str, overrides: list[str] | None = None):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        return compose(name, overrides=overrides or [], return_hydra_config=True)


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_takes_paths_and_hydra_from_the_shared_groups(name):
    cfg = _compose(name, ["checkpoint=x.ckpt"] if name in ("eval", "export") else [])
    task = cfg.task_name
    hydra = OmegaConf.to_container(cfg.hydra, resolve=False)
    assert hydra["run"]["dir"] == "${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}"
    assert hydra["sweep"]["dir"] == "${paths.sweep_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}"
    assert hydra["job"]["chdir"] is False and hydra["sweep"]["subdir"] == "${hydra.job.num}"
    assert OmegaConf.to_container(cfg.paths) == {"log_dir": "outputs", "sweep_dir": "multirun",
                                                 "output_dir": "${hydra:runtime.output_dir}"}
    assert task == {"train": "demo"}.get(name, name)  # plain mta-train is the demo
    # the top-level files carry no copy of the block of their own
    text = (CONF / f"{name}.yaml").read_text()
    top_level = [line.split(":")[0] for line in text.splitlines() if line and line[0].isalpha()]
    assert "hydra" not in top_level and "paths" not in top_level
    assert "- paths: default" in text and "- hydra: default" in text


@pytest.mark.parametrize("name", COMMANDS)
def test_the_validator_knows_exactly_the_composed_top_level_keys(name):
    cfg = _compose(name, ["checkpoint=x.ckpt"] if name in ("eval", "export") else [])
    assert set(cfg.keys()) - {"hydra"} == KNOWN_TOP_LEVEL[name]


def test_what_each_top_level_file_sets():
    train = _compose("train")
    assert train.ckpt_path is None and train.seed == 0 and train.evaluate.after_fit and train.export.enabled
    assert train.hydra.runtime.choices["experiment"] == "demo"
    assert _compose("train", ["~experiment"]).task_name == "train"
    ev = _compose("eval", ["checkpoint=x.ckpt"])
    assert (ev.split, ev.meteor, ev.mode, ev.allow_pickle) == ("val", False, None, False)
    ex = _compose("export", ["checkpoint=x.ckpt"])
    assert (ex.onnx, ex.torch_export) == (True, True)
    assert _compose("cache_text").splits == ["train", "val"]
    assert _compose("inspect").depth is None


def test_plain_train_is_the_demo():
    plain = OmegaConf.to_container(_compose("train"), resolve=False)
    demo = OmegaConf.to_container(_compose("train", ["experiment=demo"]), resolve=False)
    plain.pop("hydra"), demo.pop("hydra")
    assert plain == demo and plain["trainer"]["max_epochs"] == 5 and plain["task_name"] == "demo"


def test_callbacks_group_builds_mta_and_checkpoint_and_takes_user_callbacks(tmp_path):
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint

    from mta_plugin.cli._common import RandomStateCallback, RunConfigCallback, build_callbacks
    from mta_plugin.lightning import MTACallback

    cfg = _compose("train", ["+callbacks.lr_monitor._target_=lightning.pytorch.callbacks.LearningRateMonitor",
                             "callbacks.model_checkpoint.every_n_epochs=3"])
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path)
        del cfg["hydra"]
    callbacks = build_callbacks(cfg)
    assert [type(c) for c in callbacks] == [MTACallback, ModelCheckpoint, LearningRateMonitor, RunConfigCallback,
                                            RandomStateCallback]
    mta, ckpt = callbacks[0], callbacks[1]
    # the MTA callback is built from its config alone, like every other: it reads the captions itself
    assert mta.warm_captions is None and mta.warm_captions_from_datamodule
    assert str(mta.inference_checkpoint) == str(tmp_path / "checkpoints" / "inference.ckpt")
    off = _compose("train", ["warm_text_cache=false"])
    with open_dict(off):
        off.paths.output_dir = str(tmp_path)
        del off["hydra"]
    assert not build_callbacks(off)[0].warm_captions_from_datamodule
    assert ckpt.dirpath == str(tmp_path / "checkpoints") and ckpt.save_last and ckpt._every_n_epochs == 3
    assert "paths" not in callbacks[-2].config and callbacks[-2].config["seed"] == 0
    removed = _compose("train", ["~callbacks.model_checkpoint"])
    assert list(removed.callbacks) == ["mta"]


def test_synthetic_folder_name_follows_the_generator_settings(monkeypatch):
    monkeypatch.delenv("MTA_DATA_ROOT", raising=False)
    assert _compose("train").data.data_root == "data/synthetic_100x4_160x90_seed0"
    cfg = _compose("train", ["data.generate_if_missing.num_scenes=7", "data.image_size=[96,54]",
                             "data.generate_if_missing.seed=3"])
    assert cfg.data.data_root == "data/synthetic_7x4_96x54_seed3"


def test_tap_override_with_braces_needs_quotes():
    from hydra.errors import OverrideParseException

    with pytest.raises(OverrideParseException):
        _compose("train", ["mta.bla.tap.module=stack.caption_head.visual_blocks.{layer_index}"])
    # what the README documents: the value in double quotes, the whole override in single quotes for the shell
    cfg = _compose("train", ['mta.bla.tap.module="stack.caption_head.visual_blocks.{layer_index}"',
                             "mta.bla.layer=2"])
    from mta_plugin.config import MTAConfig

    assert MTAConfig.from_dict(OmegaConf.to_container(cfg.mta, resolve=True)).bla.tap_spec().module == (
        "stack.caption_head.visual_blocks.1")
