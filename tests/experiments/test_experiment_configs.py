"""The paper's experiments as configs: composed with Hydra and checked value by value."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf, open_dict
from omegaconf.errors import InterpolationResolutionError

from mta_plugin.config import MTAConfig

CLIP = "/models/clip-text"
PAPER_RUNS = ["tod3cap", "tod3cap_baseline", "tod3cap_stage1", "tod3cap_ablation_layer", "tod3cap_ablation_heads",
              "tod3cap_ablation_bla_objective", "tod3cap_ablation_dca_objective"]


def _compose(experiment: str, *overrides: str, hydra_cfg: bool = False):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("train", overrides=[f"experiment={experiment}", *overrides], return_hydra_config=True)
    if not hydra_cfg:  # resolvable without a running Hydra app
        with open_dict(cfg):
            cfg.paths.output_dir = "/tmp/unused"
            del cfg["hydra"]
    return cfg


def _plain(experiment: str, *overrides: str) -> dict:
    """The resolved config, without `callbacks.mta.config` (an interpolation of `mta`, compared there)."""
    cfg = OmegaConf.to_container(_compose(experiment, *overrides), resolve=True)
    mta_callback = cfg.get("callbacks", {}).get("mta", {})
    assert mta_callback.get("config") == cfg["mta"]
    mta_callback.pop("config", None)
    return cfg


def _flat(tree, prefix: str = "") -> dict:
    if not isinstance(tree, dict):
        return {prefix: tree}
    out: dict = {}
    for key, value in tree.items():
        out.update(_flat(value, f"{prefix}.{key}" if prefix else key))
    return out


def _sweep(experiment: str) -> dict:
    return dict(_compose(experiment, hydra_cfg=True).hydra.sweeper.params)


@pytest.fixture
def clip_env(monkeypatch):
    monkeypatch.setenv("MTA_CLIP_TEXT", CLIP)


def test_tod3cap_is_the_papers_setting(clip_env):
    cfg = _plain("tod3cap")
    assert cfg["trainer"]["max_epochs"] == 10 and cfg["optimizer"]["lr"] == 2e-4
    assert cfg["loss_weights"] == {"det": 10.0, "lm": 1.0}
    mta = MTAConfig.from_dict(cfg["mta"])
    assert (mta.enabled, mta.bla.enabled, mta.dca.enabled) == (True, True, True)
    assert (mta.bla.weight, mta.dca.weight, mta.bla.layer, mta.bla.objective, mta.dca.objective) == (
        1.0, 0.01, 4, "mse", "clip")
    assert mta.dca.gather_distributed is True
    assert cfg["mta"]["text_encoder"] == {"kind": "hf_clip", "name_or_path": CLIP}
    assert cfg["model"]["stack"]["preset"] == "paper" and cfg["model"]["init_from"] is None
    assert cfg["model"]["init_from_modules"] == ["stack.img_backbone", "stack.pts_bbox_head"]
    assert cfg["data"]["_target_"].endswith("NuScenesCaptionDataModule") and cfg["data"]["batch_size"] == 1
    assert cfg["data"]["generate_if_missing"] is None
    assert cfg["trainer"]["accelerator"] == "gpu"


def test_clip_path_override_wins_over_the_environment(clip_env):
    cfg = _plain("tod3cap", "mta.text_encoder.name_or_path=/elsewhere/clip")
    assert cfg["mta"]["text_encoder"]["name_or_path"] == "/elsewhere/clip"


def test_missing_clip_path_names_the_override_key_and_the_variable(monkeypatch):
    monkeypatch.delenv("MTA_CLIP_TEXT", raising=False)
    with pytest.raises(InterpolationResolutionError) as info:
        _plain("tod3cap")
    message = str(info.value)
    assert "mta.text_encoder.name_or_path" in message and "MTA_CLIP_TEXT" in message and "HINT" in message


def test_the_baseline_needs_no_text_encoder(monkeypatch):
    monkeypatch.delenv("MTA_CLIP_TEXT", raising=False)
    cfg = _plain("tod3cap_baseline")
    assert cfg["mta"]["enabled"] is False and cfg["mta"]["text_encoder"]["name_or_path"] is None


def test_tod3cap_baseline_differs_only_in_mta_enabled_and_task_name(clip_env):
    mta, base = _flat(_plain("tod3cap")), _flat(_plain("tod3cap_baseline"))
    assert set(mta) == set(base)
    assert {k for k in mta if mta[k] != base[k]} == {"mta.enabled", "task_name"}
    assert (mta["task_name"], base["task_name"], base["mta.enabled"]) == ("tod3cap", "tod3cap_baseline", False)


def test_stage1_trains_the_detector_alone(clip_env):
    stage1, joint = _flat(_plain("tod3cap_stage1")), _flat(_plain("tod3cap"))
    assert (stage1["loss_weights.lm"], stage1["loss_weights.det"], stage1["mta.enabled"]) == (0.0, 10.0, False)
    assert stage1["trainer.max_epochs"] == 24
    changed = {k for k in joint if joint[k] != stage1[k]}
    assert changed == {"loss_weights.lm", "model.loss_weights.lm", "mta.enabled", "task_name", "trainer.max_epochs"}


def test_init_from_reaches_the_model(clip_env):
    cfg = _plain("tod3cap", "model.init_from=/runs/stage1/last.ckpt")
    assert cfg["model"]["init_from"] == "/runs/stage1/last.ckpt"


@pytest.mark.parametrize(("experiment", "bla", "dca", "sweep"), [
    ("ablation_bla_objective", True, False, {"mta.bla.objective": "mse,cosine,clip"}),
    ("ablation_dca_objective", False, True, {"mta.dca.objective": "clip,mse,cosine"}),
    ("ablation_layer", True, False, {"mta.bla.layer": "1,4,8"}),
    ("ablation_heads", True, True, {"mta": "disabled,bla_only,dca_only,default"}),
])
def test_demo_ablations_run_one_head_as_the_paper_does(experiment, bla, dca, sweep):
    mta = MTAConfig.from_dict(_plain(experiment)["mta"])
    assert (mta.bla.enabled, mta.dca.enabled) == (bla, dca)
    assert _sweep(experiment) == sweep
    assert _plain(experiment)["model"]["stack"]["preset"] == "demo"


@pytest.mark.parametrize("name", ["layer", "heads", "bla_objective", "dca_objective"])
def test_paper_scale_twins_are_the_demo_ablations_on_top_of_tod3cap(name, clip_env):
    twin, demo = _plain(f"tod3cap_ablation_{name}"), _plain(f"ablation_{name}")
    assert _sweep(f"tod3cap_ablation_{name}") == _sweep(f"ablation_{name}")
    assert (twin["mta"]["bla"]["enabled"], twin["mta"]["dca"]["enabled"]) == (
        demo["mta"]["bla"]["enabled"], demo["mta"]["dca"]["enabled"])
    flat_twin, flat_paper = _flat(twin), _flat(_plain("tod3cap"))
    changed = {k for k in flat_paper if flat_paper[k] != flat_twin[k]}
    assert changed <= {"task_name", "mta.bla.enabled", "mta.dca.enabled"}
    assert flat_twin["task_name"] == f"tod3cap_ablation_{name}"


@pytest.mark.parametrize(("choice", "bla", "dca"), [
    ("disabled", None, None), ("bla_only", True, False), ("dca_only", False, True), ("default", True, True)])
def test_every_arm_of_the_paper_scale_head_ablation_keeps_the_paper_settings(choice, bla, dca, clip_env):
    cfg = _plain("tod3cap_ablation_heads", f"mta={choice}")
    mta = MTAConfig.from_dict(cfg["mta"])
    if choice == "disabled":
        assert not mta.enabled
    else:
        assert (mta.bla.enabled, mta.dca.enabled) == (bla, dca)
    assert (mta.bla.weight, mta.dca.weight, mta.bla.layer, mta.dca.gather_distributed) == (1.0, 0.01, 4, True)
    assert cfg["mta"]["text_encoder"]["kind"] == "hf_clip" and cfg["trainer"]["max_epochs"] == 10


def test_compare_sweeps_four_arms_over_five_seeds_at_one_thread():
    assert _sweep("compare") == {"mta": "disabled,bla_only,dca_only,default", "seed": "0,1,2,3,4"}
    demo, cfg = _flat(_plain("demo")), _flat(_plain("compare"))
    # what compare changes from the demo: its name, one torch thread, 3 epochs instead of 5
    assert {k: cfg[k] for k in demo if demo[k] != cfg[k]} == {"task_name": "compare", "torch_threads": 1,
                                                               "trainer.max_epochs": 3}
    arms = {c: MTAConfig.from_dict(_plain("compare", f"mta={c}")["mta"])
            for c in ("disabled", "bla_only", "dca_only", "default")}
    assert {c: (a.enabled, a.bla.enabled, a.dca.enabled) for c, a in arms.items()} == {
        "disabled": (False, True, True), "bla_only": (True, True, False), "dca_only": (True, False, True),
        "default": (True, True, True)}


def test_the_tod3cap_text_encoder_block_builds_a_clip_text_tower(tmp_path, monkeypatch):
    import importlib.util
    from pathlib import Path

    from mta_plugin.text import build_text_encoder

    helpers = Path(__file__).resolve().parents[1] / "text" / "_text_helpers.py"
    spec = importlib.util.spec_from_file_location("_text_helpers", helpers)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.save_tiny_clip(tmp_path / "clip", seed=0)
    monkeypatch.setenv("MTA_CLIP_TEXT", str(tmp_path / "clip"))
    encoder = build_text_encoder(_plain("tod3cap")["mta"]["text_encoder"])
    assert encoder.identity.startswith("hf-clip:clip:") and encoder.dim == 24  # the tiny tower's projection_dim
    assert tuple(encoder.encode(["the car"]).shape) == (1, 24)
