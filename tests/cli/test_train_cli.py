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
TINY_DATA = TINY[:3]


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
                "CIDEr@0.25", "GT-CIDEr", "GT-BLEU-4", "GT-ROUGE-L", "GT-NLL", "GT-PPL", "GT-objects"):
        assert key in on_disk["metrics"], key
    assert on_disk["metrics"]["GT-objects"] > 0 and on_disk["metrics"]["GT-NLL"] > 0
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
    for ckpt, gt_box in (("last.ckpt", True), ("inference.ckpt", False)):
        # the command's own data defaults (100 scenes, other folder) are not used: the checkpoint's data is
        cfg = _cfg(tmp / ckpt, "eval", [f"checkpoint={out / 'checkpoints' / ckpt}", f"gt_box_captions={gt_box}"])
        payload = run_eval(cfg, overrides=[])
        assert payload["data"]["data_root"] == str(tmp.parent / "data")
        assert payload["metrics"]["NDS"] == pytest.approx(results["metrics"]["NDS"], abs=1e-9)
        assert payload["metrics"]["CIDEr@0.5"] == pytest.approx(results["metrics"]["CIDEr@0.5"], abs=1e-9)
        if gt_box:
            for key in ("GT-CIDEr", "GT-NLL", "GT-objects"):
                assert payload["metrics"][key] == pytest.approx(results["metrics"][key], abs=1e-9), key
        else:  # gt_box_captions=false: left out of results.json
            assert not [k for k in payload["metrics"] if k.startswith("GT-")]
    report = run_export(_cfg(tmp, "export", [f"checkpoint={out / 'checkpoints/last.ckpt'}"]), overrides=[])
    assert report["ok"] and report["graph_identical"]
    assert not (tmp / "data").exists()  # the commands' own data_root: nothing was generated there


def test_a_dataset_generated_with_other_settings_is_refused(trained):
    from mta_plugin.cli._common import build_datamodule
    from mta_plugin.errors import DataFormatError

    tmp, _ = trained
    cfg = _cfg(tmp, "train", ["data.generate_if_missing.num_scenes=6", "data.image_size=[96,54]"])  # same root
    with pytest.raises(DataFormatError, match=r"generated with others \(generate_if_missing: \{'num_scenes': 5"):
        build_datamodule(cfg)
    manifest = json.loads((tmp.parent / "data" / "mta_synthetic.json").read_text())
    assert manifest["generate_if_missing"]["num_scenes"] == 5 and manifest["image_size"] == [96, 54]


def test_a_data_override_that_differs_warns(trained):
    from mta_plugin.errors import MTAWarning

    tmp, results = trained
    out = Path(results["output_dir"])
    cfg = _cfg(tmp / "override", "eval", ["data.batch_size=1", f"checkpoint={out / 'checkpoints' / 'last.ckpt'}"])
    with pytest.warns(MTAWarning, match=r"`data.batch_size` overridden: 1 instead of the checkpoint's 2"):
        payload = run_eval(cfg, overrides=["data.batch_size=1"])
    assert payload["data"]["batch_size"] == 1 and payload["data"]["data_root"] == str(tmp.parent / "data")


def _strings(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, list | tuple):
        for v in value:
            yield from _strings(v)
    elif isinstance(value, str):
        yield value


def test_a_moved_run_folder_still_evaluates_and_exports(trained, tmp_path, monkeypatch):
    tmp, results = trained
    out = Path(results["output_dir"])
    for name in ("last.ckpt", "inference.ckpt"):
        payload = torch.load(out / "checkpoints" / name, weights_only=True)
        found = [s for s in _strings({k: v for k, v in payload.items() if k != "state_dict"}) if str(out) in s]
        assert not found, (name, found)  # no path into the run folder is stored
    moved = tmp_path / "elsewhere" / "run"
    moved.parent.mkdir()
    out.rename(moved)
    monkeypatch.chdir(tmp_path)
    try:
        for ckpt in ("last.ckpt", "inference.ckpt"):
            cfg = _cfg(tmp_path / ckpt, "eval", [f"checkpoint={moved / 'checkpoints' / ckpt}"])
            payload = run_eval(cfg, overrides=[])
            assert payload["metrics"]["NDS"] == pytest.approx(results["metrics"]["NDS"], abs=1e-9)
            report = run_export(_cfg(tmp_path / ckpt, "export", [f"checkpoint={moved / 'checkpoints' / ckpt}",
                                                                 "onnx=false"]), overrides=[])
            assert report["ok"] and report["graph_identical"]
        assert not out.exists()
    finally:
        moved.rename(out)


def test_the_after_fit_evaluation_reaches_the_csv_logger(trained):
    import csv

    tmp, results = trained
    out = Path(results["output_dir"])
    rows = list(csv.DictReader((out / "logs" / "version_0" / "metrics.csv").open()))
    final = [r for r in rows if r.get("val/NDS")]
    assert len(final) == 1 and int(final[0]["step"]) == results["global_step"] == 4
    for key in ("mAP", "NDS", "CIDEr@0.5", "BLEU-4@0.5", "CIDEr@0.25", "GT-CIDEr", "GT-NLL"):
        assert float(final[0][f"val/{key}"]) == pytest.approx(results["metrics"][key], abs=1e-6), key


def test_the_after_fit_evaluation_reaches_tensorboard_and_its_hparams(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    overrides = TINY + ["logger=tensorboard", "export.enabled=false", "evaluate.bev_samples=0",
                        f"mta.text_cache_dir={tmp_path / 'cache'}", "trainer.limit_train_batches=2"]
    results = run_train(_cfg(tmp_path, overrides=overrides))
    events = EventAccumulator(str(Path(results["output_dir"]) / "tensorboard" / "version_0"),
                              size_guidance={"scalars": 0})
    events.Reload()
    tags = events.Tags()["scalars"]
    for key in ("mAP", "NDS", "CIDEr@0.5"):
        (event,) = events.Scalars(f"val/{key}")
        assert event.step == results["global_step"] == 2
        assert event.value == pytest.approx(results["metrics"][key], abs=1e-6)
    assert "hp_metric" not in tags
    content = events.PluginTagToContent("hparams")
    session = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"])
    names = {m.name.tag for m in session.experiment.metric_infos}
    assert {"val/mAP", "val/NDS", "val/CIDEr@0.5"} <= names and "hp_metric" not in names


def test_a_checkpoint_that_does_not_fit_is_summarised(trained, tmp_path):
    from mta_plugin.cli._load import load_reference_module
    from mta_plugin.errors import DataFormatError

    tmp, results = trained
    payload = torch.load(Path(results["output_dir"]) / "checkpoints" / "inference.ckpt", weights_only=True)
    payload["hyper_parameters"]["tokenizer"] = str(Path(results["output_dir"]) / "tokenizer")
    state = payload["state_dict"]
    keys = sorted(state)
    for key in keys[:7]:
        state[key] = torch.zeros(3, 1, 2)
    del state[keys[-1]]
    state["extra.weight"] = torch.zeros(1)
    torch.save(payload, tmp_path / "edited.ckpt")
    with pytest.raises(DataFormatError) as err:
        load_reference_module(tmp_path / "edited.ckpt")
    message = str(err.value)
    assert f"7 of {len(keys)} tensors have another shape" in message and ", ..." in message
    assert f"1 model keys are missing ({keys[-1]})" in message and "1 checkpoint keys are unexpected" in message
    assert "size mismatch" not in message and len(message) < 1500
    assert sum(key + " " in message for key in keys[:7]) == 5  # the first 5 of 7 named, not all


def test_bad_checkpoint_is_a_clear_error(tmp_path, trained):
    from mta_plugin.cli._load import load_reference_module
    from mta_plugin.errors import DataFormatError

    bad = tmp_path / "garbage.ckpt"
    bad.write_bytes(b"PK\x03\x04 not a checkpoint")
    with pytest.raises(DataFormatError, match=r"garbage.ckpt.*truncated zip archive"):
        load_reference_module(bad)
    foreign = tmp_path / "foreign.ckpt"
    foreign.write_text("model: yaml, not a checkpoint\n")
    with pytest.raises(DataFormatError, match=r"foreign.ckpt` to be a PyTorch checkpoint \(a zip archive\)"):
        load_reference_module(foreign)
    _, results = trained
    full = (Path(results["output_dir"]) / "checkpoints" / "last.ckpt").read_bytes()
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(full[: len(full) // 2])
    with pytest.raises(DataFormatError, match=r"cut.ckpt.*truncated") as err:
        load_reference_module(cut)
    assert "allow_pickle" not in str(err.value)
    pickled = tmp_path / "pickled.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {}, "obj": Path("x")}, pickled)
    with pytest.raises(DataFormatError, match=r"Python objects.*allow_pickle=true"):
        load_reference_module(pickled)
    with pytest.raises(DataFormatError, match="found none"):
        load_reference_module(tmp_path / "missing.ckpt")


def test_inspect_lists_tap_paths(trained, capsys):
    tmp, _ = trained
    table = run_inspect(_cfg(tmp, "inspect", TINY_DATA))
    assert "stack.caption_head.visual_blocks.3" in table and "CausalLMOutputWithPast" in table


def test_cache_text_encodes_each_caption_once(trained):
    tmp, _ = trained
    overrides = [*TINY_DATA, "mta.text_encoder.kind=hashing", "+mta.text_encoder.dim=32",
                 f"mta.text_cache_dir={tmp / 'cache2'}"]
    first = run_cache_text(_cfg(tmp, "cache_text", overrides))
    assert first["newly_encoded"] == first["unique"] > 0
    again = run_cache_text(_cfg(tmp, "cache_text", overrides))
    assert again["newly_encoded"] == 0


def test_console_script_help_runs():
    out = subprocess.run([sys.executable, "-m", "mta_plugin.cli.train", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "mta" in out.stdout
