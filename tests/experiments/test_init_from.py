"""`model.init_from`: TOD3Cap's stage 2 starts from stage 1's weights; missing / unexpected keys reported."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mta_plugin.errors import DataFormatError, MTAConfigError, ShapeError
from mta_plugin.reference import build_word_tokenizer
from mta_plugin.reference.init_from import init_from_checkpoint
from mta_plugin.reference.lit import ReferenceLitModule

STACK = dict(
    preset="demo", embed_dims=32, num_queries=20, bev_h=10, bev_w=10, backbone_channels=[8, 16], ffn_dims=64,
    qformer_dim=64, qformer_depth=2, bev_token_stride=5, num_visual_tokens=2, llm_hidden_size=64,
    llm_intermediate_size=128, llm_layers=1, adapter_layers=1, captions_per_sample=2, num_predictions=5,
)
DETECTOR = ["stack.img_backbone", "stack.pts_bbox_head"]
CAPTIONS = ["a red car parks on the left", "a pedestrian walks ahead", "a truck turns right behind the ego car"]


def _tokenizer(tmp_path: Path, captions=CAPTIONS) -> str:
    folder = tmp_path / f"tok{len(captions)}"
    if not folder.exists():
        build_word_tokenizer(captions, save_dir=folder)
    return str(folder)


def _module(tmp_path: Path, seed: int, captions=CAPTIONS, **kwargs) -> ReferenceLitModule:
    torch.manual_seed(seed)
    return ReferenceLitModule(stack=STACK, tokenizer=_tokenizer(tmp_path, captions), **kwargs)


@pytest.fixture
def stage1(tmp_path):
    """A 'stage-1' Lightning-style checkpoint (seed 1) that also holds an MTA head key."""
    module = _module(tmp_path, seed=1)
    state = dict(module.state_dict())
    state["mta.bla.proj.weight"] = torch.ones(2, 2)
    path = tmp_path / "last.ckpt"
    torch.save({"state_dict": state, "hyper_parameters": dict(module.hparams), "epoch": 3}, path)
    return module, path


def _same(a: torch.nn.Module, b: torch.nn.Module, prefix: str) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    keys = [k for k in sa if k.startswith(prefix)]
    return bool(keys) and all(torch.equal(sa[k], sb[k]) for k in keys)


def test_detector_modules_come_from_the_checkpoint_and_the_captioner_stays_fresh(tmp_path, stage1):
    source, path = stage1
    fresh = _module(tmp_path, seed=2)
    module = _module(tmp_path, seed=2, init_from=str(path), init_from_modules=DETECTOR)
    assert _same(module, source, "stack.img_backbone.") and _same(module, source, "stack.pts_bbox_head.")
    assert _same(module, fresh, "stack.caption_head.") and not _same(module, source, "stack.caption_head.")
    report = module.init_from_report
    detector_keys = [k for k in source.state_dict() if k.split(".")[1] in ("img_backbone", "pts_bbox_head")]
    assert report["loaded"] == len(detector_keys) > 0
    assert report["missing"] == [] and report["unexpected"] == [] and report["modules"] == DETECTOR
    assert "init_from" not in module.hparams and "init_from_modules" not in module.hparams


def test_every_shared_key_without_modules_and_the_mta_keys_are_unexpected(tmp_path, stage1, caplog):
    source, path = stage1
    module = _module(tmp_path, seed=2, init_from=str(path))
    assert _same(module, source, "stack.")
    report = module.init_from_report
    assert report["loaded"] == len(source.state_dict()) and report["missing"] == []
    assert report["unexpected"] == ["mta.bla.proj.weight"]
    assert "1 unexpected keys: mta.bla.proj.weight" in caplog.text


def test_keys_the_checkpoint_lacks_are_missing(tmp_path):
    module = _module(tmp_path, seed=1)
    state = {k: v for k, v in module.state_dict().items() if not k.startswith("stack.caption_head.")}
    path = tmp_path / "detector.ckpt"
    torch.save(state, path)  # a bare state dict works too
    target = _module(tmp_path, seed=2)
    report = init_from_checkpoint(target, path)
    captioner = sorted(k for k in target.state_dict() if k.startswith("stack.caption_head."))
    assert report["missing"] == captioner and report["loaded"] == len(state)


def test_shape_mismatches_are_refused_with_a_summary_and_nothing_is_loaded(tmp_path):
    other = _module(tmp_path, seed=1, captions=CAPTIONS + ["an entirely new vocabulary of words appears here"])
    path = tmp_path / "other.ckpt"
    torch.save({"state_dict": other.state_dict()}, path)
    target = _module(tmp_path, seed=2)
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with pytest.raises(ShapeError, match=r"mismatches: stack\.caption_head\..*checkpoint \(\d+, 64\) vs model"):
        init_from_checkpoint(target, path)
    assert all(torch.equal(before[k], v) for k, v in target.state_dict().items())
    assert init_from_checkpoint(target, path, DETECTOR)["loaded"] > 0  # the detector still matches


def test_bad_inputs_are_clear_errors(tmp_path, stage1):
    _, path = stage1
    target = _module(tmp_path, seed=2)
    with pytest.raises(DataFormatError, match="no such file"):
        init_from_checkpoint(target, tmp_path / "nope.ckpt")
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataFormatError, match="torch checkpoint"):
        init_from_checkpoint(target, tmp_path / "junk.ckpt")
    with pytest.raises(MTAConfigError, match=r"unknown \['stack.decoder'\].*HINT"):
        init_from_checkpoint(target, path, ["stack.decoder"])
    torch.save({"state_dict": {"foo.weight": torch.zeros(1)}}, tmp_path / "foreign.ckpt")
    with pytest.raises(MTAConfigError, match="got none"):
        init_from_checkpoint(target, tmp_path / "foreign.ckpt")


@pytest.mark.slow
def test_two_stage_recipe_through_mta_train(tmp_path):
    from hydra import compose, initialize_config_module
    from omegaconf import open_dict

    from mta_plugin.cli.train import run_train

    tiny = ["data.generate_if_missing.num_scenes=4", "data.generate_if_missing.samples_per_scene=2",
            "data.image_size=[96,54]", "trainer.max_epochs=1", "trainer.limit_train_batches=2",
            "trainer.limit_val_batches=1", "evaluate.bev_samples=0", "export.enabled=false",
            "mta.text_encoder.kind=hashing", "+mta.text_encoder.dim=32", f"mta.text_cache_dir={tmp_path / 'c'}"]

    def run(name: str, overrides: list[str]) -> dict:
        with initialize_config_module("mta_plugin.conf", version_base="1.3"):
            cfg = compose("train", overrides=tiny + overrides)
        with open_dict(cfg):
            cfg.paths.output_dir = str(tmp_path / name)
            cfg.data.data_root = str(tmp_path / "data")
        return run_train(cfg)

    run("stage1", ["mta=disabled", "loss_weights.lm=0"])
    ckpt = tmp_path / "stage1" / "checkpoints" / "last.ckpt"
    run("stage2", [f"model.init_from={ckpt}", "model.init_from_modules=[stack.img_backbone,stack.pts_bbox_head]"])
    report = json.loads((tmp_path / "stage2" / "results.json").read_text())["init_from"]
    assert report["path"] == str(ckpt) and report["loaded"] > 0
    assert report["missing"] == [] and report["unexpected"] == []
