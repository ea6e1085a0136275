"""``experiment=paper_regime``: a caption-pretrained, frozen LLM (stage 0) and a stage-1 detector, cached and shared.

Checked against the stages' own files: the arm's LLM weights after training are the stage-0 folder's tensors
(frozen for real, not only flagged), the detector modules start from stage 1's ``last.ckpt``, a second arm reuses
both folders without rebuilding them, and an incomplete folder is rebuilt.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf, open_dict
from safetensors.torch import load_file

from mta_plugin.cli.train import run_train
from mta_plugin.errors import MTAConfigError
from mta_plugin.reference.stages import (
    DETECTOR_DEFAULTS,
    STAGE_FILE,
    detector_stage_key,
    prepare_stages,
    pretrain_caption_lm,
)

TINY = [
    "experiment=paper_regime",
    "data.generate_if_missing.num_scenes=5",
    "data.generate_if_missing.samples_per_scene=2",
    "data.image_size=[96,54]",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=3",
    "evaluate.after_fit=false",
    "export.enabled=false",
    "mta.text_encoder.kind=hashing",
    "+mta.text_encoder.dim=32",
    "stages.caption_lm.steps=20",
    "stages.caption_lm.batch_size=8",
    "stages.detector.epochs=1",
]


def _cfg(tmp_path: Path, name: str, overrides: list[str] = ()):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("train", overrides=TINY + list(overrides))
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / name)
        cfg.data.data_root = str(tmp_path / "data")
        cfg.mta.text_cache_dir = str(tmp_path / "cache")
        cfg.stages.cache_dir = str(tmp_path / "stages")
    return cfg


@pytest.mark.slow
def test_paper_regime_trains_on_a_frozen_stage0_llm_and_a_stage1_detector_shared_by_arms(tmp_path):
    mta = run_train(_cfg(tmp_path, "mta"))
    stage0, stage1 = Path(mta["stages"]["caption_lm"]), Path(mta["stages"]["detector"])
    assert (stage0 / STAGE_FILE).is_file() and (stage1 / STAGE_FILE).is_file()
    # the detector modules came from stage 1, every key of them
    stage1_state = torch.load(stage1 / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    detector_keys = [k for k in stage1_state if k.startswith(("stack.img_backbone.", "stack.pts_bbox_head."))]
    assert mta["init_from"]["loaded"] == len(detector_keys) > 0
    # the LLM trained in the arm is the stage-0 LLM, bit for bit (frozen), except LLaMA-Adapter's own tensors
    llm = load_file(stage0 / "llm" / "model.safetensors")
    state = torch.load(Path(mta["output_dir"]) / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    prefix = "stack.caption_head.llm.base_model.model."
    # LLaMA-Adapter wraps each adapted attention module: `self_attn.model.*` holds the original `self_attn.*`
    base = {k[len(prefix):].replace("self_attn.model.", "self_attn."): v for k, v in state.items()
            if k.startswith(prefix) and "adaption_" not in k}
    assert set(llm) <= set(base), sorted(set(llm) - set(base))[:5]
    assert all(torch.equal(base[k], llm[k]) for k in llm)
    adapter = [k for k in state if "adaption_" in k]
    assert adapter  # the adapter trained (it exists; the gates start at 0)
    # a second arm reuses both stages: same folders, stage files untouched
    mtimes = {p: (p / STAGE_FILE).stat().st_mtime_ns for p in (stage0, stage1)}
    baseline = run_train(_cfg(tmp_path, "baseline", ["mta=disabled", "seed=3"]))
    assert baseline["stages"] == mta["stages"]
    assert {p: (p / STAGE_FILE).stat().st_mtime_ns for p in (stage0, stage1)} == mtimes
    saved = OmegaConf.load(Path(baseline["output_dir"]) / "config.yaml")
    assert saved.model.stack.llm_path == str(stage0 / "llm")
    assert saved.model.init_from == str(stage1 / "checkpoints" / "last.ckpt")


def test_stage0_language_model_learns_the_captions(tmp_path):
    captions = [f"a {c} car about {d} meters away in front of the ego car." for c in ("red", "blue", "parked")
                for d in range(1, 30)]
    sizes = {"llm_hidden_size": 32, "llm_layers": 1, "llm_heads": 2, "llm_intermediate_size": 64,
             "num_visual_tokens": 2, "max_caption_tokens": 20}
    settings = {"steps": 60, "batch_size": 16, "lr": 3e-3, "weight_decay": 0.0, "warmup_steps": 5, "seed": 0}
    report = pretrain_caption_lm(captions, captions[:10], sizes, settings, tmp_path / "llm", progress=False)
    uniform = math.log(report["vocab_size"])
    assert report["first_loss"] > 0.8 * uniform  # starts near chance
    assert report["val_nll"] < 0.5 * uniform  # and learns the template
    assert (tmp_path / "llm" / "config.json").is_file() and (tmp_path / "llm" / "tokenizer.json").is_file()
    config = json.loads((tmp_path / "llm" / "config.json").read_text())
    assert config["max_position_embeddings"] == 2 + 20 + 64


def test_stage_folder_without_stage_file_is_rebuilt(tmp_path):
    cfg = _cfg(tmp_path, "run", ["stages.detector.enabled=false"])
    first = Path(prepare_stages(cfg).stages.used.caption_lm)
    (first / STAGE_FILE).unlink()  # as if the process died before finishing
    (first / "llm" / "model.safetensors").write_bytes(b"half-written")
    again = Path(prepare_stages(_cfg(tmp_path, "run2", ["stages.detector.enabled=false"])).stages.used.caption_lm)
    assert again == first and (again / STAGE_FILE).is_file()
    assert load_file(again / "llm" / "model.safetensors")  # a real file again


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["+stages.caption_lm.epochs=3"], r"stages.caption_lm.*unknown \['epochs'\]"),
        (["+stages.stage2={}"], r"`stages`.*unknown \['stage2'\]"),
        (["stages.caption_lm.steps=0"], r"stages.caption_lm.steps.*positive int"),
        (["model.stack.llm_path=/models/llama"], r"model.stack.llm_path.*stages.caption_lm"),
        (["model.init_from=/x.ckpt"], r"model.init_from.*stages.detector"),
    ],
)
def test_stage_settings_are_checked_before_any_work(tmp_path, overrides, match):
    with pytest.raises(MTAConfigError, match=match):
        prepare_stages(_cfg(tmp_path, "bad", overrides))
    assert not (tmp_path / "stages").exists()


def test_the_arms_settings_do_not_reach_the_detector_stage_key(tmp_path):
    settings = dict(DETECTOR_DEFAULTS)
    key = detector_stage_key(_cfg(tmp_path, "a", ["mta=disabled", "seed=0"]), settings)
    # another arm, seed, length and console (a 40-step monitored run) share stage 1
    other = ["mta=default", "seed=4", "trainer.max_epochs=7", "trainer.max_steps=40", "trainer.log_every_n_steps=1",
             "trainer.enable_progress_bar=false", "~callbacks.model_checkpoint", "model.metrics.coherence=false",
             # the caption head's own build keys (stage 1 builds the preset's caption head, LM loss weight 0)
             "+model.stack.qformer_depth=2", "+model.stack.box_input=gt", "+model.stack.num_visual_tokens=2"]
    assert detector_stage_key(_cfg(tmp_path, "b", other), settings) == key
    # what stage 1 trains does change it
    for changed in (["optimizer.lr=1e-2"], ["data.generate_if_missing.num_scenes=6"], ["torch_threads=1"]):
        assert detector_stage_key(_cfg(tmp_path, "c", changed), settings) != key, changed
    assert detector_stage_key(_cfg(tmp_path, "d"), {**settings, "epochs": 2}) != key
