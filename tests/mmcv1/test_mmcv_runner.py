"""The TOD3Cap recipe under mmcv 1.7.2's own runner: config, registry build, hooks, checkpoints, resume.

Runs in its own environment (``bash tests/mmcv1/run.sh``); skipped with that reason where mmcv 1.x is absent.
The detector (``_mmcv_stack.TinyBEVFormer``) is an mmcv ``BaseModule`` with TOD3Cap's module names and call
pattern, built from ``tod3cap_stage3_mta.py`` (a config file holding ``mta=dict(...)``) by mmcv's registry,
wrapped in ``MMDataParallel`` and trained by ``EpochBasedRunner`` / ``IterBasedRunner`` with the recipe's hooks.
"""

from __future__ import annotations

import json
import math
import types
import warnings
from pathlib import Path

import pytest
import torch

pytest.importorskip("mmcv.runner", reason="mmcv 1.x is not installed here: tests/mmcv1 run in their own "
                                          "environment, `bash tests/mmcv1/run.sh`")

import mmcv  # noqa: E402
from mmcv.parallel import MMDataParallel, collate  # noqa: E402
from mmcv.runner import LogBuffer, OptimizerHook, build_optimizer, load_checkpoint  # noqa: E402

from mta_plugin.errors import MTAWarning  # noqa: E402
from mta_plugin.integrations.mmcv import MTAOptimizerHook, attach_mta  # noqa: E402
from mta_plugin.selectors import Selector  # noqa: E402
from tests.mmcv1 import _mmcv_stack as S  # noqa: E402

MTA_LOG_KEYS = ("loss_mta", "mta_bla", "mta_dca", "mta_num_objects", "mta_grad_norm")


def _run(work_dir: Path, seed: int = 0, model: dict | None = None, resume_from: str | None = None,
         optimizer_config: dict | None = None, **overrides):
    cfg = S.load_config(work_dir=str(work_dir), **overrides)
    detector = S.build_detector(model if model is not None else cfg.model, seed=seed)
    return S.train_detector(detector, cfg, resume_from=resume_from, optimizer_config=optimizer_config)


def _detector(runner) -> torch.nn.Module:
    return runner.model.module


def _stack_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model.state_dict().items() if not k.startswith("mta.")}


def _different(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> list[str]:
    assert a.keys() == b.keys()
    return [k for k in a if not torch.equal(a[k], b[k])]


def _log(work_dir: Path) -> list[dict]:
    lines = [json.loads(line) for line in (work_dir / "log.log.json").read_text().splitlines()]
    return [line for line in lines if line.get("mode") == "train"]


def _bare_model_cfg() -> dict:
    cfg = S.load_config().model
    cfg.pop("mta")
    return cfg


def _zero_weights(cfg_model) -> dict:
    model = cfg_model.deepcopy() if hasattr(cfg_model, "deepcopy") else dict(cfg_model)
    model.mta.bla.weight = 0.0
    model.mta.dca.weight = 0.0
    return model


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("mmcv1")


@pytest.fixture(scope="module")
def straight(work):
    """Two epochs of EpochBasedRunner with the recipe's config: MTA on, MTACheckpointHook every epoch."""
    return _run(work / "straight")


# ---------------------------------------------------------------------------------------------- the config
def test_the_config_prints_and_round_trips_the_single_quoted_select_does_not(tmp_path):
    cfg = S.load_config()
    text = cfg.pretty_text  # TOD3Cap's train.py: cfg.dump(...) and meta['config'] = cfg.pretty_text
    again = mmcv.Config.fromstring(text, ".py")
    assert again.model.mta.to_dict() == cfg.model.mta.to_dict()
    cfg.dump(str(tmp_path / "dumped.py"))
    assert mmcv.Config.fromfile(str(tmp_path / "dumped.py")).model.mta.to_dict() == cfg.model.mta.to_dict()
    # the form the recipe used to show: mmcv writes f"'{v}'" and yapf rejects the result
    single = "['all_cls_scores'][-1]"
    cfg.model.mta.dca.cls_tap.select = single
    with pytest.raises(Exception, match="invalid syntax"):
        _ = cfg.pretty_text
    cfg.model.mta.dca.cls_tap.select = '["all_cls_scores"][-1]'
    cfg.model.mta.exclude_captions = ["The object's ignored"]  # a string in a list is printed with repr: fine
    assert "The object's ignored" in cfg.pretty_text
    cfg.model.mta.dca.cls_tap.select = single
    # both forms select the same thing
    assert Selector(single).steps == Selector('["all_cls_scores"][-1]').steps
    with pytest.warns(MTAWarning, match=r"`mta\.dca\.cls_tap\.select`.*double quotes"):
        detector = S.DETECTORS.build(cfg.model)
    assert detector.mta_controller.taps["dca_cls"].spec.select == single


def test_the_printable_config_builds_without_warning_and_disabled_or_absent_mta_attaches_nothing():
    cfg = S.load_config()
    with warnings.catch_warnings():
        warnings.simplefilter("error", MTAWarning)
        detector = S.DETECTORS.build(cfg.model)
    assert type(cfg.model.mta).__module__.startswith("mmcv")  # what mmcv's registry hands __init__
    assert detector.mta_controller.taps["bla"].spec.module == "llama_adapter.visual_blocks.3"
    assert detector.mta_controller.taps["dca_caption"].spec.call == "all"
    assert detector.mta is detector.mta_controller.heads
    off = cfg.model.deepcopy()
    off.mta.enabled = False
    for model_cfg in (off, _bare_model_cfg()):
        bare = S.DETECTORS.build(model_cfg)
        assert bare.mta_controller is None and not hasattr(bare, "mta")
    assert attach_mta(torch.nn.Linear(2, 2), None) is None


def test_paramwise_custom_keys_reach_the_heads():
    cfg = S.load_config()
    detector = MMDataParallel(S.DETECTORS.build(cfg.model))
    optimizer_cfg = cfg.optimizer.deepcopy()
    optimizer_cfg.paramwise_cfg.custom_keys["mta."] = dict(lr_mult=10.0, decay_mult=0.0)
    optimizer = build_optimizer(detector, optimizer_cfg)
    group_of = {id(p): g for g in optimizer.param_groups for p in g["params"]}
    heads = list(detector.module.mta.parameters())
    assert heads and all(group_of[id(p)]["lr"] == pytest.approx(2e-3) for p in heads)
    assert all(group_of[id(p)]["weight_decay"] == 0.0 for p in heads)
    backbone = list(detector.module.img_backbone.parameters())
    assert all(group_of[id(p)]["lr"] == pytest.approx(2e-5) for p in backbone)


def test_captions_reach_forward_train_as_lists_of_strings_through_the_scatter():
    dataset = S.TinyCaptionDataset()
    batch = collate([dataset[0], dataset[1]], samples_per_gpu=2)
    inputs, kwargs = MMDataParallel(torch.nn.Linear(1, 1)).scatter((), batch, [-1])
    texts = kwargs[0]["gt_captiontexts_3d"]
    assert texts == [dataset[0]["gt_captiontexts_3d"].data, dataset[1]["gt_captiontexts_3d"].data]
    assert all(isinstance(t, str) for sample in texts for t in sample)
    assert kwargs[0]["img"].shape == (2, 3, 12, 12) and isinstance(kwargs[0]["gt_bboxes_3d"], list)


# -------------------------------------------------------------------------------------------------- training
def test_epoch_runner_logs_the_mta_terms_and_sums_only_the_losses(straight, work):
    lines = _log(work / "straight")
    assert len(lines) == 8  # 2 epochs x 4 iterations, logged every iteration
    for line in lines:
        assert set(MTA_LOG_KEYS) <= set(line), sorted(line)
        losses = sum(v for k, v in line.items() if "loss" in k and k != "loss")
        assert line["loss"] == pytest.approx(losses, abs=1e-4)  # _parse_losses summed loss_mta, not mta_*
        assert all(math.isfinite(line[k]) for k in MTA_LOG_KEYS)


def test_the_heads_are_in_the_optimizer_and_trained(straight):
    detector = _detector(straight)
    heads = dict(detector.mta.named_parameters())
    in_optimizer = {id(p) for g in straight.optimizer.param_groups for p in g["params"]}
    assert heads and all(id(p) in in_optimizer for p in heads.values())
    fresh = S.DETECTORS.build(S.load_config().model)  # the heads start from `mta.seed`, whatever the global seed
    moved = [n for n, p in fresh.mta.named_parameters() if not torch.equal(p, heads[n])]
    trainable = [n for n, p in heads.items() if p.requires_grad]
    assert len(moved) == len(trainable) > 0


def test_bare_checkpoints_load_strictly_into_the_detector_built_without_mta(straight, work):
    folder = work / "straight"
    assert {p.name for p in folder.glob("*.pth")} == {"epoch_1.pth", "epoch_2.pth", "latest.pth",
                                                     "bare_epoch_1.pth", "bare_epoch_2.pth"}
    expected = _stack_state(_detector(straight))
    bare = S.DETECTORS.build(_bare_model_cfg())
    load_checkpoint(bare, str(folder / "bare_epoch_2.pth"), strict=True)
    assert _different(bare.state_dict(), expected) == []
    payload = torch.load(folder / "bare_epoch_1.pth", weights_only=True)
    assert payload["meta"] == {"epoch": 1, "iter": 4, "model": "TinyBEVFormer", "bare": True}
    assert not any(k.startswith("mta.") for k in payload["state_dict"])
    runner_ckpt = torch.load(folder / "epoch_2.pth", weights_only=True)  # the RNG states are plain data too
    assert any(k.startswith("mta.") for k in runner_ckpt["state_dict"])
    with pytest.raises(RuntimeError, match="unexpected key"):
        load_checkpoint(S.DETECTORS.build(_bare_model_cfg()), str(folder / "epoch_2.pth"), strict=True)


def test_iter_based_runner_trains_logs_and_writes_bare_checkpoints(work):
    folder = work / "iters"
    runner = _run(folder, **{"runner": dict(_delete_=True, type="IterBasedRunner", max_iters=3),
                             "checkpoint_config.by_epoch": False, "checkpoint_config.interval": 1,
                             "checkpoint_config.max_keep_ckpts": 1, "workflow": [("train", 1)]})
    assert runner.iter == 3
    # a bare file beside each checkpoint, and max_keep_ckpts removes the old bare files with the old checkpoints
    assert {p.name for p in folder.glob("*iter_*.pth")} == {"iter_3.pth", "bare_iter_3.pth"}
    assert [line["iter"] for line in _log(folder)] == [1, 2, 3]
    assert all(set(MTA_LOG_KEYS) <= set(line) for line in _log(folder))
    bare = S.DETECTORS.build(_bare_model_cfg())
    load_checkpoint(bare, str(folder / "bare_iter_3.pth"), strict=True)
    assert _different(bare.state_dict(), _stack_state(_detector(runner))) == []


# ---------------------------------------------------------------------------------------- the bare-run checks
MAX_NORM = 0.05
CLIP = {"optimizer_config.grad_clip.max_norm": MAX_NORM, "runner.max_epochs": 1}
PLAIN_HOOK = dict(type="OptimizerHook", grad_clip=dict(max_norm=MAX_NORM, norm_type=2))


@pytest.fixture(scope="module")
def bare_clipped(work):
    """The detector without MTA, one epoch, mmcv's own OptimizerHook with TOD3Cap's clipping made active."""
    return _run(work / "bare_clipped", model=_bare_model_cfg(), optimizer_config=PLAIN_HOOK, **CLIP)


def test_the_optimizer_hook_clips_the_detector_and_the_heads_each_by_its_own_norm():
    cfg = S.load_config()
    detector = MMDataParallel(S.build_detector(cfg.model))
    dataset = S.TinyCaptionDataset()
    data = collate([dataset[0], dataset[1]], samples_per_gpu=2)
    head_ids = {id(p) for p in detector.module.mta.parameters()}
    groups = {"stack": [p for p in detector.parameters() if p.requires_grad and id(p) not in head_ids],
              "heads": [p for p in detector.parameters() if p.requires_grad and id(p) in head_ids]}

    def norms() -> dict[str, float]:
        return {k: float(torch.nn.utils.get_total_norm([p.grad for p in v if p.grad is not None]))
                for k, v in groups.items()}

    def clipped_by(hook) -> tuple[dict[str, float], dict[str, float], LogBuffer]:
        optimizer = torch.optim.SGD(detector.parameters(), lr=0.0)  # lr 0: the step leaves the weights alone
        torch.manual_seed(3)
        outputs = detector.train_step(data, optimizer)
        outputs["loss"].backward(retain_graph=True)
        before = norms()
        runner = types.SimpleNamespace(model=detector, optimizer=optimizer, outputs=outputs, log_buffer=LogBuffer())
        hook.before_run(runner)
        hook.after_train_iter(runner)  # zero_grad, backward, clip, step
        return before, norms(), runner.log_buffer

    before, after, log = clipped_by(MTAOptimizerHook(grad_clip=dict(max_norm=MAX_NORM, norm_type=2)))
    assert min(before.values()) > MAX_NORM  # both are clipped
    assert after["stack"] == pytest.approx(MAX_NORM, rel=1e-4) and after["heads"] == pytest.approx(MAX_NORM, rel=1e-4)
    assert log.val_history["grad_norm"][-1] == pytest.approx(before["stack"], rel=1e-5)
    assert log.val_history["mta_grad_norm"][-1] == pytest.approx(before["heads"], rel=1e-5)
    # the control: mmcv's OptimizerHook clips both by their joint norm, so the heads set the detector's factor
    _, joint, log = clipped_by(OptimizerHook(grad_clip=dict(max_norm=MAX_NORM, norm_type=2)))
    total = math.hypot(before["stack"], before["heads"])
    assert joint["stack"] == pytest.approx(MAX_NORM * before["stack"] / total, rel=1e-4)
    assert log.val_history["grad_norm"][-1] == pytest.approx(total, rel=1e-5)


def test_zero_weights_with_grad_clip_train_the_detector_bitwise_as_the_bare_run(work, bare_clipped):
    """λ1 = λ2 = 0 under TOD3Cap's `grad_clip`, clipping active: with MTAOptimizerHook the detector is bitwise."""
    zero = _run(work / "zero_clipped", model=_zero_weights(S.load_config().model), **CLIP)
    assert all(line["grad_norm"] > MAX_NORM for line in _log(work / "bare_clipped"))  # clipping is active
    assert [line["loss_mta"] for line in _log(work / "zero_clipped")] == [0.0] * 4
    assert _different(_stack_state(_detector(zero)), _detector(bare_clipped).state_dict()) == []
    assert [line["grad_norm"] for line in _log(work / "zero_clipped")] == [
        line["grad_norm"] for line in _log(work / "bare_clipped")]


def test_fp16_hook_clips_apart_too(work):
    """MTAFp16OptimizerHook, λ = 0, clipping active: bitwise the bare run with mmcv's Fp16OptimizerHook.

    On this CPU machine torch's GradScaler disables itself (no CUDA): the fp16 hook's code path runs (unscale,
    clip, scaler step), its loss scaling does not. Not run on a GPU here."""
    fp16 = dict(grad_clip=dict(max_norm=MAX_NORM, norm_type=2), loss_scale=512.0, distributed=False)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*CUDA is not available.*")
        bare = _run(work / "bare_fp16", model=_bare_model_cfg(),
                    optimizer_config=dict(type="Fp16OptimizerHook", **fp16), **CLIP)
        zero = _run(work / "zero_fp16", model=_zero_weights(S.load_config().model),
                    optimizer_config=dict(type="MTAFp16OptimizerHook", **fp16), **CLIP)
    hook = next(h for h in zero.hooks if type(h).__name__ == "MTAFp16OptimizerHook")
    assert not hook.loss_scaler.is_enabled()
    assert all("mta_grad_norm" in line for line in _log(work / "zero_fp16"))
    assert _different(_stack_state(_detector(zero)), _detector(bare).state_dict()) == []


def test_disabled_mta_trains_bitwise_as_the_bare_run(work, bare_clipped):
    off_model = S.load_config().model.deepcopy()
    off_model.mta.enabled = False
    off = _run(work / "off", model=off_model, **CLIP)  # the config's MTAOptimizerHook: mmcv's without a controller
    assert _detector(off).mta_controller is None
    assert _different(_detector(off).state_dict(), _detector(bare_clipped).state_dict()) == []
    assert [line["loss"] for line in _log(work / "off")] == [line["loss"] for line in _log(work / "bare_clipped")]
    assert not list((work / "off").glob("bare_*.pth"))  # a detector without MTA: its checkpoint is the bare one


def test_resume_continues_bitwise_with_dropout_and_random_positives(straight, work):
    """Epoch 2 resumed from the straight run's epoch-1 checkpoint ends where the straight run ended.

    The detector draws random numbers every step (dropout, TOD3Cap's randperm of the positives): without
    the saved streams (the control, `save_rng=False`) the resumed run ends elsewhere."""
    checkpoint = str(work / "straight" / "epoch_1.pth")
    resumed = _run(work / "resumed", seed=1, resume_from=checkpoint)  # another seed: the streams come back
    assert resumed.epoch == 2
    assert _different(_detector(resumed).state_dict(), _detector(straight).state_dict()) == []
    assert [line["loss"] for line in _log(work / "resumed")] == [line["loss"] for line in _log(work / "straight")[4:]]
    control = _run(work / "resumed_without_rng", seed=1, resume_from=checkpoint,
                   **{"checkpoint_config.save_rng": False})
    assert _different(_detector(control).state_dict(), _detector(straight).state_dict()) != []


# ------------------------------------------------------------------------------------------------ init_weights
XAVIER = dict(type="Xavier", layer="Linear")


def test_init_weights_with_a_layer_init_cfg_leaves_the_heads_as_mta_initialised():
    cfg = S.load_config().model
    cfg.init_cfg = XAVIER
    S.set_random_seed(0)
    detector = S.DETECTORS.build(cfg)
    heads = {k: v.clone() for k, v in detector.mta.state_dict().items()}
    detector.init_weights()  # tools/train.py, right after build_model
    assert _different(detector.mta.state_dict(), heads) == []
    bare_cfg = _bare_model_cfg()
    bare_cfg.init_cfg = XAVIER
    S.set_random_seed(0)
    bare = S.DETECTORS.build(bare_cfg)
    bare.init_weights()
    assert _different(_stack_state(detector), bare.state_dict()) == []  # and the detector as without MTA
    assert detector.mta_controller.attached and detector.mta is detector.mta_controller.heads
    # the control: mmcv's BaseModule.init_weights itself reaches the heads
    S.set_random_seed(0)
    unguarded = S.DETECTORS.build(cfg)
    before = {k: v.clone() for k, v in unguarded.mta.state_dict().items()}
    type(unguarded).init_weights(unguarded)
    assert len(_different(unguarded.mta.state_dict(), before)) > 0
