"""MTAModel and MTACheckpointHook with mmengine's real Runner, OptimWrapper and DDP wrapper."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
import torch

pytest.importorskip("mmengine", reason="mmengine is not installed (pip install 'mta-plugin[mmengine]')")

from mmengine.optim import build_optim_wrapper  # noqa: E402
from mmengine.registry import MODELS, DefaultScope  # noqa: E402
from mmengine.runner import Runner, load_checkpoint  # noqa: E402

from mta_plugin.errors import MTAConfigError, MTAError  # noqa: E402
from mta_plugin.integrations.mmengine import MTAModel  # noqa: E402
from tests.integrations import _mmengine_stack as S  # noqa: E402

LOSS_KEYS = ("loss_det", "loss_lm", "loss_mta_bla", "loss_mta_dca")


def _train(work_dir: Path, name: str, model: dict, max_iters: int = 4, **extra) -> Runner:
    runner = Runner(**S.runner_config(work_dir / name, model, max_iters=max_iters, name=name, **extra))
    runner.train()
    return runner


def _state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model.state_dict().items() if isinstance(v, torch.Tensor)}


def _assert_bitwise(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"differ: {different}"


@pytest.fixture(scope="module")
def work_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("mmengine")


@pytest.fixture(scope="module")
def straight(work_dir) -> Runner:
    """Four iterations with MTA on, checkpoints every 2 and bare checkpoints beside them."""
    return _train(work_dir, "straight", S.wrapper_config(), custom_hooks=[{"type": "MTACheckpointHook"}])


@pytest.fixture(scope="module")
def bare_run(work_dir) -> Runner:
    """The user's model alone, same Runner config: the baseline."""
    return _train(work_dir, "bare", {"type": "MTATinyStack"})


def test_training_logs_the_alignment_terms_and_sums_only_the_losses(straight, work_dir):
    scalars = {k: float(v.current()) for k, v in straight.message_hub.log_scalars.items()}
    for key in (*LOSS_KEYS, "mta_bla", "mta_dca", "mta_bla_cosine", "mta_dca_top1", "mta_num_objects",
                "mta_skipped_nonfinite"):
        assert f"train/{key}" in scalars, sorted(scalars)
    # parse_losses summed the four loss terms and left the diagnostics out
    assert scalars["train/loss"] == pytest.approx(sum(scalars[f"train/{k}"] for k in LOSS_KEYS), rel=1e-6)
    assert scalars["train/loss_mta_dca"] == pytest.approx(0.01 * scalars["train/mta_dca"], rel=1e-5)
    # and the runner's visualizer wrote them to its scalars file
    rows = [json.loads(line) for line in next((work_dir / "straight").rglob("scalars.json")).read_text().splitlines()]
    assert [r["step"] for r in rows if "loss_mta_bla" in r] == [1, 2, 3, 4]


def test_heads_are_in_the_optimizer_and_trained(straight):
    model = straight.model
    heads = list(model.mta.parameters())
    in_optimizer = {id(p) for g in straight.optim_wrapper.optimizer.param_groups for p in g["params"]}
    assert heads and all(id(p) in in_optimizer for p in heads)
    assert any(name.startswith("model.mta.") for name, _ in model.named_parameters())
    fresh = MODELS.build(S.wrapper_config())  # the heads initialise from `mta.seed`: what training started from
    before = dict(fresh.model.mta.named_parameters())
    moved = [n for n, p in model.model.mta.named_parameters() if not torch.equal(p.detach(), before[n])]
    assert len(moved) == len(before)


def test_resume_is_bitwise_equal_to_training_straight(straight, work_dir, monkeypatch):
    # mmengine 0.10.7 resumes with a plain torch.load, which torch >= 2.6 makes weights_only: its own message hub
    # (HistoryBuffer) then fails to load, with or without MTA. The bare checkpoints load weights_only.
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    _train(work_dir, "first_half", S.wrapper_config(), max_iters=2)
    resumed = _train(work_dir, "resumed", S.wrapper_config(), load_from=str(work_dir / "first_half" / "iter_2.pth"),
                     resume=True)
    assert resumed.iter == 4
    _assert_bitwise(_state(resumed.model), _state(straight.model))
    assert resumed.model.mta.stats == straight.model.mta.stats  # the counters came back through _extra_state


def test_resume_with_dropout_is_bitwise_with_the_random_state_hook(work_dir, monkeypatch):
    """Dropout draws every step: the hook's saved streams make the resume bitwise; without it the run drifts."""
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")  # mmengine's own resume (see the test above)
    model = S.wrapper_config(model={"type": "MTATinyDropoutStack"})
    hooks = {"custom_hooks": [{"type": "MTARandomStateHook"}]}
    straight = _train(work_dir, "dropout_straight", model, **hooks)
    _train(work_dir, "dropout_half", model, max_iters=2, **hooks)
    checkpoint = work_dir / "dropout_half" / "iter_2.pth"
    assert torch.load(checkpoint, weights_only=False)["mta_rng_state"]["torch"].dtype == torch.uint8
    resumed = _train(work_dir, "dropout_resumed", model, load_from=str(checkpoint), resume=True, **hooks)
    _assert_bitwise(_state(resumed.model), _state(straight.model))
    control = _train(work_dir, "dropout_resumed_without_hook", model, load_from=str(checkpoint), resume=True)
    assert any(not torch.equal(a, b) for a, b in zip(_state(control.model).values(), _state(straight.model).values()))


def test_random_state_hook_leaves_a_load_from_without_resume_alone(work_dir):
    """A new run from old weights (iteration 0) keeps its own seeded streams."""
    from mta_plugin.integrations.mmengine import MTARandomStateHook

    hook = MTARandomStateHook()
    hook.after_load_checkpoint(None, {"mta_rng_state": {"torch": torch.zeros(0)}})  # would fail if restored
    hook.before_train(type("R", (), {"iter": 0, "epoch": 0, "train_loop": None})())
    assert hook._pending is None


def test_disabled_mta_trains_bitwise_as_the_bare_model(work_dir, bare_run):
    bare = bare_run
    off = _train(work_dir, "off", S.wrapper_config(S.mta_config(enabled=False)))
    assert off.model.mta is None and not hasattr(off.model.model, "mta")
    _assert_bitwise(_state(off.model.model), _state(bare.model))
    assert float(off.message_hub.get_scalar("train/loss").current()) == float(
        bare.message_hub.get_scalar("train/loss").current()
    )


def test_zero_weights_train_the_users_model_bitwise_as_the_bare_model(work_dir, bare_run):
    """λ1 = λ2 = 0 with the heads attached and optimised: the user's parameters follow the bare run exactly."""
    bare = bare_run
    zero = _train(work_dir, "zero", S.wrapper_config(S.mta_config(bla={**S.mta_config()["bla"], "weight": 0.0},
                                                                  dca={**S.mta_config()["dca"], "weight": 0.0})))
    assert float(zero.message_hub.get_scalar("train/loss_mta_bla").current()) == 0.0
    user = {k: v for k, v in _state(zero.model.model).items() if not k.startswith("mta.")}
    _assert_bitwise(user, _state(bare.model))


def test_bare_checkpoint_loads_strictly_into_the_users_model(straight, work_dir):
    folder = work_dir / "straight"
    assert {p.name for p in folder.glob("bare_*.pth")} == {"bare_iter_2.pth", "bare_iter_4.pth", "bare_final.pth"}
    expected = {k: v for k, v in straight.model.model.state_dict().items() if not k.startswith("mta.")}
    for name in ("bare_iter_4.pth", "bare_final.pth"):
        user = MODELS.build({"type": "MTATinyStack"})
        load_checkpoint(user, str(folder / name), strict=True)
        _assert_bitwise(user.state_dict(), expected)
    for name in ("bare_iter_2.pth", "bare_final.pth"):
        payload = torch.load(folder / name, weights_only=True)  # plain tensors and numbers only
        assert not any(k.startswith(("mta.", "model.")) for k in payload["state_dict"])
        assert payload["meta"]["iter"] == (2 if name == "bare_iter_2.pth" else 4)
    # guard: the runner's own checkpoint carries the wrapper prefix and the heads, and does not load strictly
    runner_keys = torch.load(folder / "iter_4.pth", weights_only=False)["state_dict"]
    assert any(k.startswith("model.mta.") for k in runner_keys)
    with pytest.raises(RuntimeError, match="Unexpected key"):
        MODELS.build({"type": "MTATinyStack"}).load_state_dict(runner_keys, strict=True)


@pytest.mark.parametrize("key", ["mta", "model.mta."])
def test_paramwise_custom_keys_set_the_heads_lr(key):
    model = MODELS.build(S.wrapper_config())
    wrapper = build_optim_wrapper(model, {"optimizer": {"type": "AdamW", "lr": 1e-3},
                                          "paramwise_cfg": {"custom_keys": {key: {"lr_mult": 10.0}}}})
    lr = {id(p): g["lr"] for g in wrapper.optimizer.param_groups for p in g["params"]}
    heads = {id(p) for p in model.mta.parameters()}
    assert [lr[i] for i in heads] == pytest.approx([1e-2] * len(heads))
    assert {v for k, v in lr.items() if k not in heads} == {1e-3}


def test_clip_grad_clips_the_heads_apart_from_the_users_model():
    model = MODELS.build(S.wrapper_config())
    wrapper = build_optim_wrapper(model, {"constructor": "MTAOptimWrapperConstructor", "clip_grad": {"max_norm": 0.05},
                                          "optimizer": {"type": "SGD", "lr": 0.1}})
    data = model.data_preprocessor(torch.utils.data.default_collate([S.TinyDataset()[i] for i in range(2)]), True)
    sum(v for k, v in model(**data, mode="loss").items() if "loss" in k).backward()
    heads = [p for p in model.mta.parameters() if p.grad is not None]
    stack = [p for p in model.parameters() if p.grad is not None and all(p is not h for h in heads)]
    before = [torch.nn.utils.get_total_norm([p.grad for p in ps]) for ps in (stack, heads)]
    assert min(before) > 0.05  # both get clipped
    wrapper._clip_grad()
    hub = wrapper.message_hub
    assert float(hub.get_scalar("train/grad_norm").current()) == pytest.approx(float(before[0]), rel=1e-6)
    assert float(hub.get_scalar("train/mta_grad_norm").current()) == pytest.approx(float(before[1]), rel=1e-6)
    for params in (stack, heads):
        assert float(torch.nn.utils.get_total_norm([p.grad for p in params])) == pytest.approx(0.05, rel=1e-4)


def test_zero_weights_with_clip_grad_train_bitwise_as_the_bare_model_with_it(work_dir):
    """With mmengine's default constructor this run is not bitwise the bare one (checked by hand on this stack):
    its one norm over a longer parameter list rounds differently, even with the heads' gradients all zero."""
    clip = {"optim_wrapper": {"optimizer": {"type": "AdamW", "lr": 1e-2}, "clip_grad": {"max_norm": 0.1}}}
    bare = _train(work_dir, "bare_clipped", {"type": "MTATinyStack"}, **clip)
    clip["optim_wrapper"]["constructor"] = "MTAOptimWrapperConstructor"
    mta = S.mta_config(bla={**S.mta_config()["bla"], "weight": 0.0}, dca={**S.mta_config()["dca"], "weight": 0.0})
    zero = _train(work_dir, "zero_clipped", S.wrapper_config(mta), **clip)
    user = {k: v for k, v in _state(zero.model.model).items() if not k.startswith("mta.")}
    _assert_bitwise(user, _state(bare.model))
    assert zero.message_hub.get_scalar("train/grad_norm").current() == bare.message_hub.get_scalar(
        "train/grad_norm").current()


def test_predict_and_tensor_modes_are_the_bare_models_and_preprocessing_runs_once():
    torch.manual_seed(0)
    user = MODELS.build({"type": "MTATinyStack"})
    torch.manual_seed(0)
    model = MODELS.build(S.wrapper_config())
    _assert_bitwise(_state(user), {k: v for k, v in _state(model.model).items() if not k.startswith("mta.")})
    batch = model.data_preprocessor({"inputs": torch.randn(2, S.QUERIES, S.IN)}, False)
    for mode in ("tensor", "predict"):
        out, ref = model(batch["inputs"], None, mode=mode), user(batch["inputs"], None, mode=mode)
        flat = torch.utils._pytree.tree_leaves(out), torch.utils._pytree.tree_leaves(ref)
        assert all(torch.equal(a, b) for a, b in zip(*flat)) and len(flat[0]) == len(flat[1])
    assert model.data_preprocessor is model.model.data_preprocessor
    calls = []
    model.data_preprocessor.register_forward_hook(lambda *args: calls.append(1))
    data = torch.utils.data.default_collate([S.TinyDataset()[i] for i in range(2)])
    log_vars = model.train_step(data, build_optim_wrapper(model, {"optimizer": {"type": "SGD", "lr": 0.1}}))
    assert len(calls) == 1 and "loss_mta_bla" in log_vars


def test_the_users_init_cfg_initialises_the_users_model_alone():
    """An init_cfg such as Xavier on every Linear would otherwise reach the heads (the user's model holds them)."""
    user_cfg = {"type": "MTATinyStack", "init_cfg": {"type": "Xavier", "layer": "Linear"}}
    torch.manual_seed(0)
    user = MODELS.build(user_cfg)
    user.init_weights()
    torch.manual_seed(0)
    model = MODELS.build(S.wrapper_config(model=user_cfg))
    heads = {k: v.clone() for k, v in model.model.mta.state_dict().items()}
    model.init_weights()
    _assert_bitwise(model.model.mta.state_dict(), heads)  # their own init (BLA's zero last layer) is kept
    _assert_bitwise({k: v for k, v in model.model.state_dict().items() if not k.startswith("mta.")}, user.state_dict())
    assert model.model.mta is model.mta.heads and model.mta.attached


def test_a_downstream_scope_finds_the_wrapper_and_builds_its_own_model():
    """As under mmdet3d (`default_scope='mmdet3d'`): MTAModel from the root registry, the user's model in scope."""
    cfg = S.wrapper_config(model={"type": "ScopedTinyStack"})
    with pytest.raises(KeyError, match="ScopedTinyStack"):
        MODELS.build(cfg)  # no scope: the root registry alone does not know the downstream model
    with DefaultScope.overwrite_default_scope("mta_test_scope"):
        for registry in (MODELS, S.SCOPED_MODELS):
            model = registry.build(cfg)
            assert type(model) is MTAModel and type(model.model) is S.TinyStack and model.mta.attached


def test_bare_context_is_the_users_model_without_mta():
    model = MTAModel(model=S.TinyStack(), mta=S.mta_config(), targets=S.tiny_targets,
                     text_encoder={"kind": "hashing", "dim": 12})
    with model.bare() as bare:
        assert bare is model.model and not hasattr(bare, "mta")
    assert model.model.mta is model.mta.heads


def test_missing_dimensions_and_bad_targets_are_config_errors():
    cfg = S.wrapper_config(S.mta_config(bla={"tap": {"module": "qformer.{layer_index}", "select": "[:, 0]"}}))
    with pytest.raises(MTAConfigError, match=r"`mta.bla.in_dim`.*probe"):
        MODELS.build(cfg)
    with pytest.raises(MTAConfigError, match="package.module:function"):
        MODELS.build({**S.wrapper_config(), "targets": "no_colon_here"})
    with pytest.raises(MTAConfigError, match="importable"):
        MODELS.build({**S.wrapper_config(), "targets": "tests.integrations._mmengine_stack:missing"})
    bad = MTAModel(model={"type": "MTATinyStack"}, mta=S.mta_config(), targets=lambda *a: {"labels": 1},
                   text_encoder={"kind": "hashing", "dim": 12})
    data = bad.data_preprocessor(torch.utils.data.default_collate([S.TinyDataset()[0]]), True)
    with pytest.raises(MTAError, match="keys among"):
        bad(**data, mode="loss")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_ddp_on_gloo_keeps_every_rank_equal_and_trains_the_heads(work_dir):
    """mmengine's Runner with launcher='pytorch', two CPU processes on gloo, different data per rank."""
    folder = work_dir / "ddp"
    folder.mkdir()
    # fork: the ranks inherit the imported torch + mmengine (spawn re-imports them: ~30 s more on 2 cores)
    torch.multiprocessing.start_processes(S.ddp_worker, args=(2, _free_port(), str(folder)), nprocs=2, join=True,
                                          start_method="fork")
    ranks = [torch.load(folder / f"rank{r}.pt", weights_only=False) for r in range(2)]
    assert ranks[0]["wrapper"] == "MMDistributedDataParallel"
    _assert_bitwise(ranks[0]["state"], ranks[1]["state"])  # gradients were all-reduced, heads included
    assert "train/loss_mta_bla" in ranks[0]["scalars"] and "train/loss_mta_dca" in ranks[0]["scalars"]
    # each rank saw other data: the local losses differ although the parameters agree
    assert ranks[0]["scalars"]["train/loss"] != ranks[1]["scalars"]["train/loss"]
    fresh = MODELS.build(S.wrapper_config())  # the heads' initial values (seeded by `mta.seed`)
    heads = {n: p for n, p in fresh.named_parameters() if n.startswith("model.mta.")}
    assert heads and all(not torch.equal(p.detach(), ranks[0]["state"][n]) for n, p in heads.items())
