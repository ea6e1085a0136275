"""Config values are checked before any work starts; the message names the key at fault."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_module
from omegaconf import open_dict

from mta_plugin.cli._validate import validate_config
from mta_plugin.errors import MTAConfigError


def _cfg(name: str, overrides: list[str]):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose(name, overrides=overrides)
    with open_dict(cfg):
        cfg.paths.output_dir = "/tmp/unused"
    return cfg


@pytest.mark.parametrize("name", ["train", "eval", "export", "inspect", "cache_text"])
def test_packaged_configs_pass(name):
    validate_config(_cfg(name, ["checkpoint=x.ckpt"] if name in ("eval", "export") else []), name)


@pytest.mark.parametrize(("name", "override", "pattern"), [
    ("train", "+ckpt_pth=last.ckpt", r"`ckpt_pth`.*unknown key.*did you mean `ckpt_path`"),
    ("train", "trainer.max_epochs=abc", r"Expected `trainer.max_epochs` to be int or null, got 'abc' \(str\)"),
    ("train", "+trainer.max_epoch=3", r"`trainer.max_epoch`.*argument of `lightning.pytorch.Trainer`.*max_epochs"),
    ("train", "seed=1.5", r"`seed` to be int, got 1.5"),
    ("train", "+evaluate.bev_sample=2", r"`evaluate.bev_sample`.*did you mean `evaluate.bev_samples`"),
    ("train", "evaluate.split=train", r"`evaluate.split` to be one of 'val', 'test'"),
    ("train", "data.batch_size=two", r"`data.batch_size` to be int"),
    ("train", "+data.generate_if_missing.num_scene=3", r"`data.generate_if_missing.num_scene`.*num_scenes"),
    ("train", "+callbacks.mine=3", r"`callbacks.mine` to be a node with a `_target_`"),
    ("train", "+callbacks.mine._target_=no.such.Callback", r"`callbacks.mine._target_` to name an importable"),
    ("train", "mta.bla.layer=zero", r"layer"),
    ("eval", "meteor=yes please", r"`meteor` to be bool"),
    ("train", "evaluate.gt_box_captions=maybe", r"`evaluate.gt_box_captions` to be bool"),
    ("train", "skip_completed=sometimes", r"`skip_completed` to be bool"),
    ("train", "evaluate.gt_box_max_objects=0", r"`evaluate.gt_box_max_objects` to be a positive int or null"),
    ("train", "torch_threads=0", r"`torch_threads` to be a positive int or null"),
    ("eval", "gt_box_max_objects=-2", r"`gt_box_max_objects` to be a positive int or null"),
    ("eval", "+gt_box_caption=false", r"`gt_box_caption`.*did you mean `gt_box_captions`"),
    ("export", "+onx=false", r"`onx`.*did you mean `onnx`"),
])
def test_bad_values_name_their_key(name, override, pattern):
    overrides = [override] + (["checkpoint=x.ckpt"] if name in ("eval", "export") else [])
    with pytest.raises(MTAConfigError, match=pattern):
        validate_config(_cfg(name, overrides), name)


def test_null_switches_a_callback_off():
    validate_config(_cfg("train", ["callbacks.model_checkpoint=null"]), "train")


@pytest.mark.parametrize("name", ["eval", "export"])
def test_a_missing_checkpoint_is_named(name):
    with pytest.raises(MTAConfigError, match=r"`checkpoint` to name a checkpoint file, got none. HINT: checkpoint="):
        validate_config(_cfg(name, []), name)
