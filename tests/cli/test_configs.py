"""Every packaged config composes; overrides reach the objects; the demo and baseline differ only by MTA."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from hydra.utils import instantiate
from omegaconf import OmegaConf, open_dict

from mta_plugin.config import MTAConfig

CONF = Path(__file__).resolve().parents[2] / "src" / "mta_plugin" / "conf"
EXPERIMENTS = sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))
MTA_FILES = sorted(p.stem for p in (CONF / "mta").glob("*.yaml"))


def _compose(overrides: list[str], name: str = "train"):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose(name, overrides=overrides, return_hydra_config=True)
    with open_dict(cfg):
        cfg.paths.output_dir = "/tmp/unused"
        del cfg["hydra"]
    return cfg


def test_there_are_configs():
    assert {"demo", "baseline", "tod3cap", "ablation_layer"} <= set(EXPERIMENTS)
    assert {"default", "disabled", "bla_only", "dca_only", "bla_cosine", "bla_clip", "dca_mse", "dca_cosine"} <= set(
        MTA_FILES
    )


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_composes_and_its_mta_block_validates(experiment, monkeypatch):
    monkeypatch.setenv("MTA_CLIP_TEXT", "/models/clip")  # the tod3cap* experiments read their CLIP folder from it
    cfg = _compose([f"experiment={experiment}"])
    OmegaConf.resolve(cfg)
    mta = MTAConfig.from_dict(cfg.mta)
    assert cfg.trainer._target_ == "lightning.pytorch.Trainer"
    if experiment == "baseline":
        assert not mta.enabled
    if experiment == "tod3cap":
        assert cfg.trainer.max_epochs == 10 and cfg.optimizer.lr == 2e-4
        assert (cfg.loss_weights.det, cfg.loss_weights.lm, mta.bla.weight, mta.dca.weight) == (10.0, 1.0, 1.0, 0.01)
        assert cfg.model.stack.preset == "paper"


@pytest.mark.parametrize("name", MTA_FILES)
def test_every_mta_group_file_validates(name):
    cfg = _compose([f"mta={name}"])
    MTAConfig.from_dict(cfg.mta)


def test_demo_and_baseline_differ_only_by_mta():
    demo = OmegaConf.to_container(_compose(["experiment=demo"]), resolve=True)
    base = OmegaConf.to_container(_compose(["experiment=baseline"]), resolve=True)
    assert demo["mta"]["enabled"] and not base["mta"]["enabled"]
    demo.pop("mta"), base.pop("mta")
    demo["callbacks"]["mta"].pop("config"), base["callbacks"]["mta"].pop("config")  # = ${mta}
    demo.pop("task_name"), base.pop("task_name")
    assert demo == base


PAPER_TWINS = sorted(e.removeprefix("tod3cap_") for e in EXPERIMENTS
                     if e.startswith("tod3cap_") and e.removeprefix("tod3cap_") in EXPERIMENTS)


def test_there_are_paper_scale_twins():
    assert set(PAPER_TWINS) == {"ablation_bla_objective", "ablation_dca_objective", "ablation_heads",
                                "ablation_layer", "baseline"}


@pytest.mark.parametrize("name", ["demo", *PAPER_TWINS])
def test_a_paper_scale_experiment_is_its_demo_twin_at_scale_paper(name, monkeypatch):
    monkeypatch.setenv("MTA_CLIP_TEXT", "/models/clip")
    paper_name = "tod3cap" if name == "demo" else f"tod3cap_{name}"
    paper = _compose([f"experiment={paper_name}"])
    twin = _compose([f"experiment={name}", "scale=paper"])
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        sweeps = [compose("train", overrides=overrides, return_hydra_config=True).hydra.sweeper.params
                  for overrides in ([f"experiment={paper_name}"], [f"experiment={name}", "scale=paper"])]
    assert sweeps[0] == sweeps[1]
    paper, twin = (OmegaConf.to_container(c, resolve=True) for c in (paper, twin))
    assert (paper.pop("task_name"), twin.pop("task_name")) == (paper_name, name)
    paper["callbacks"]["mta"].pop("config"), twin["callbacks"]["mta"].pop("config")  # = ${mta}
    assert paper == twin
    # the paper-scale file says only which demo experiment it runs and its own name: nothing is copied
    own = OmegaConf.load(CONF / "experiment" / f"{paper_name}.yaml")
    assert set(own) == {"defaults", "task_name"}
    assert list(own.defaults) == [name, {"override /scale": "paper"}]


def test_overrides_reach_the_config():
    cfg = _compose(["mta.bla.layer=1", "mta.dca.weight=0.05", "mta.bla.objective=cosine"])
    mta = MTAConfig.from_dict(cfg.mta)
    assert mta.bla.tap_spec().module == "stack.caption_head.visual_blocks.0"
    assert mta.dca.weight == 0.05 and mta.bla.objective == "cosine"


def test_ablation_sweeps_are_declared():
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("train", overrides=["experiment=ablation_layer"], return_hydra_config=True)
    assert str(cfg.hydra.sweeper.params["mta.bla.layer"]) == "1,4,8"


LOGGER_FILES = sorted(p.stem for p in (CONF / "logger").glob("*.yaml"))
LOGGER_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}  # the optional ones


@pytest.mark.parametrize("name", LOGGER_FILES)
def test_logger_files_instantiate(name, tmp_path, monkeypatch):
    if name in LOGGER_PACKAGES:
        pytest.importorskip(LOGGER_PACKAGES[name])  # mta-plugin[loggers] (wandb, mlflow) / [all] (tensorboard)
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)  # restored after: MTAMLFlowLogger sets it
    cfg = _compose([f"logger={name}"])
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path)
    logger = instantiate(cfg.logger)
    assert type(logger).__name__.endswith("Logger") and str(tmp_path) in str(logger.save_dir), name


def test_there_are_logger_files():
    assert {"csv", "tensorboard", "wandb", "mlflow"} <= set(LOGGER_FILES)


@pytest.mark.parametrize("group", ["data", "trainer"])
def test_group_files_instantiate(group, tmp_path):
    for path in sorted((CONF / group).glob("*.yaml")):
        if group == "trainer" and path.stem != "cpu":  # gpu / ddp need their hardware; composed above
            assert _compose([f"trainer={path.stem}"]).trainer._target_ == "lightning.pytorch.Trainer"
            continue
        cfg = _compose([f"{group}={path.stem}"])
        with open_dict(cfg):
            cfg.paths.output_dir = str(tmp_path)
            if group == "data":
                cfg.data.data_root = str(tmp_path / "data")
        obj = instantiate(cfg[group])
        assert obj is not None, path


@pytest.mark.parametrize(("name", "prefix"), [("train", "evaluate."), ("eval", "")])
def test_gt_box_evaluation_is_on_by_default_and_its_overrides_validate(name, prefix):
    from mta_plugin.cli._validate import validate_config

    extra = ["checkpoint=x.ckpt"] if name == "eval" else []
    plain = validate_config(_compose(extra, name), name)
    block = plain["evaluate"] if name == "train" else plain
    assert block["gt_box_captions"] is True and block["gt_box_max_objects"] is None
    plain = validate_config(_compose([*extra, f"{prefix}gt_box_captions=false", f"{prefix}gt_box_max_objects=3"],
                                     name), name)
    block = plain["evaluate"] if name == "train" else plain
    assert block["gt_box_captions"] is False and block["gt_box_max_objects"] == 3


def test_evaluate_block_reaches_the_module_metrics():
    from mta_plugin.cli.train import _set_gt_box_evaluation
    from mta_plugin.reference.lit import DEFAULT_METRICS

    class Module:
        metrics_cfg = dict(DEFAULT_METRICS)

    module = Module()
    assert module.metrics_cfg["gt_box_captions"] is True
    cfg = _compose(["evaluate.gt_box_captions=false", "evaluate.gt_box_max_objects=2"])
    _set_gt_box_evaluation(module, cfg.evaluate)
    assert (module.metrics_cfg["gt_box_captions"], module.metrics_cfg["gt_box_max_objects"]) == (False, 2)
