"""A demo-sized ``mta-train`` run on CPU: artifacts, export parity, metrics, eval/export/inspect commands."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import open_dict

from mta_plugin.cli.cache_text import run_cache_text
from mta_plugin.cli.evaluate import run_eval
from mta_plugin.cli.export import run_export
from mta_plugin.cli.inspect import run_inspect
from mta_plugin.cli.train import run_train

TINY = [
    "data.generate_if_missing.num_scenes=5",
    "data.generate_if_missing.samples_per_scene=2",
    "data.image_size=[96,54]",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=4",
    "trainer.limit_val_batches=1",
    "evaluate.bev_samples=1",
    "mta.text_encoder.kind=hashing",
    "+mta.text_encoder.dim=32",
]


def _cfg(tmp_path: Path, name: str = "train", overrides: list[str] | None = None):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose(name, overrides=overrides or [])
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / name)
        cfg.data.data_root = str(tmp_path.parent / "data")
    return cfg


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    results = run_train(_cfg(tmp, overrides=TINY + ["mta.text_cache_dir=" + str(tmp / "cache")]))
    return tmp, results


def test_train_leaves_every_artifact(trained):
    tmp, results = trained
    out = Path(results["output_dir"])
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["export"]["graph_identical"] is True
    assert on_disk["export"]["max_abs_diff"] == 0.0 and on_disk["export"]["ok"] is True
    for key in ("mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "CIDEr@0.5", "BLEU-4@0.5", "ROUGE-L@0.5",
                "CIDEr@0.25"):
        assert key in on_disk["metrics"], key
    assert on_disk["mta"]["enabled"] and on_disk["mta"]["stats"]["steps"] == 4
    for rel in ("checkpoints/last.ckpt", "checkpoints/inference.ckpt", "export/model.pt2", "config.yaml",
                "bev/bev_00.png", "plots/pr_curves.png", "tokenizer/tokenizer.json"):
        assert (out / rel).is_file(), rel
    assert (out / "bev" / "bev_00.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    inference = torch.load(out / "checkpoints" / "inference.ckpt", weights_only=True)
    assert not any(k.startswith("mta.") for k in inference["state_dict"])
    full = torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)
    assert any(k.startswith("mta.") for k in full["state_dict"])
    metrics_csv = (out / "logs" / "version_0" / "metrics.csv").read_text()
    assert "train/mta/bla_epoch" in metrics_csv and "train/mta/dca_epoch" in metrics_csv


def test_eval_and_export_commands_on_both_checkpoints(trained):
    tmp, results = trained
    out = Path(results["output_dir"])
    for ckpt in ("last.ckpt", "inference.ckpt"):
        cfg = _cfg(tmp / ckpt, "eval", ["data.image_size=[96,54]", f"checkpoint={out / 'checkpoints' / ckpt}"])
        payload = run_eval(cfg)
        assert payload["metrics"]["NDS"] == pytest.approx(results["metrics"]["NDS"], abs=1e-9)
        assert payload["metrics"]["CIDEr@0.5"] == pytest.approx(results["metrics"]["CIDEr@0.5"], abs=1e-9)
    report = run_export(_cfg(tmp, "export", ["data.image_size=[96,54]", f"checkpoint={out / 'checkpoints/last.ckpt'}"]))
    assert report["ok"] and report["graph_identical"]


def test_bad_checkpoint_is_a_clear_error(tmp_path):
    from mta_plugin.cli._load import load_reference_module
    from mta_plugin.errors import DataFormatError

    bad = tmp_path / "truncated.ckpt"
    bad.write_bytes(b"PK\x03\x04 not a checkpoint")
    with pytest.raises(DataFormatError, match="truncated.ckpt"):
        load_reference_module(bad)
    with pytest.raises(DataFormatError, match="found none"):
        load_reference_module(tmp_path / "missing.ckpt")


def test_inspect_lists_tap_paths(trained, capsys):
    tmp, _ = trained
    table = run_inspect(_cfg(tmp, "inspect", ["data.image_size=[96,54]"]))
    assert "stack.caption_head.visual_blocks.3" in table and "CausalLMOutputWithPast" in table


def test_cache_text_encodes_each_caption_once(trained):
    tmp, _ = trained
    overrides = ["data.image_size=[96,54]", "mta.text_encoder.kind=hashing", "+mta.text_encoder.dim=32",
                 f"mta.text_cache_dir={tmp / 'cache2'}"]
    first = run_cache_text(_cfg(tmp, "cache_text", overrides))
    assert first["newly_encoded"] == first["unique"] > 0
    again = run_cache_text(_cfg(tmp, "cache_text", overrides))
    assert again["newly_encoded"] == 0


def test_console_script_help_runs():
    out = subprocess.run([sys.executable, "-m", "mta_plugin.cli.train", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "mta" in out.stdout
