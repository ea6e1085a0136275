"""The Fabric recipe (examples/recipes/fabric_loop.py), run as written: one process, DDP on gloo, λ = 0 parity.

The recipe's own functions are imported and run, so what is tested is what the recipe tells a user to write.

Why ``strategy="ddp_spawn"`` for the two-process test: Fabric's ``"ddp"`` on CPU launches with
``_SubprocessScriptLauncher``, which starts rank 1 by re-running ``sys.argv`` (``python -m pytest ...``): inside
pytest that runs the whole test session again in the child. ``"ddp_spawn"`` is the same ``DDPStrategy`` launched
with ``torch.multiprocessing`` (``_MultiProcessingLauncher``): ``fabric.launch(fn)`` runs ``fn`` in 2 spawned
processes and returns rank 0's result.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

import torch
from lightning.fabric import Fabric
from lightning.fabric.loggers import CSVLogger
from lightning.fabric.wrappers import _FabricModule
from torch.nn.parallel import DistributedDataParallel

from mta_plugin import get_mta, inference_state_dict

RECIPE_PATH = Path(__file__).resolve().parents[2] / "examples" / "recipes" / "fabric_loop.py"


def _load_recipe() -> Any:
    name = "mta_fabric_loop_recipe"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, RECIPE_PATH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


recipe = _load_recipe()


def _heads(mta: Any) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in mta.heads.state_dict().items()}


def test_one_process_trains_the_heads_through_the_wrapper_and_exports_the_bare_model(tmp_path):
    torch.set_num_threads(1)
    fabric = Fabric(accelerator="cpu", devices=1, loggers=CSVLogger(tmp_path))
    model, optimizer, mta = recipe.setup(fabric)
    assert isinstance(model, _FabricModule) and model.module is mta.model  # the wrapper holds the original
    assert get_mta(model) is mta  # found through the wrapper's attribute fallthrough too
    start = _heads(mta)
    with mta.step():  # the hooks sit on the original's submodules and fire through the wrapper
        model(recipe.make_batch(0, 0)["x"])
        assert mta.taps["bla"].get().shape == (6, recipe.DIM)
    losses = recipe.train(fabric, model, optimizer, mta, steps=4)
    assert all(torch.isfinite(torch.tensor(losses)))
    moved = [k for k, v in _heads(mta).items() if not torch.equal(v, start[k])]
    assert len(moved) == len(start), sorted(set(start) - set(moved))
    bare, report = recipe.export_bare(model)
    assert report.ok and report.graph_identical, report.summary
    through_wrapper = inference_state_dict(model)  # the wrapper itself also works
    assert list(through_wrapper) == list(bare.state_dict()) and not any(k.startswith("mta.") for k in through_wrapper)
    assert all(torch.equal(v, bare.state_dict()[k]) for k, v in through_wrapper.items())
    assert mta.attached and hasattr(mta.model, "mta")  # export left MTA attached
    fabric.loggers[0].finalize("success")
    header = next(tmp_path.rglob("metrics.csv")).read_text().splitlines()[0].split(",")
    assert {"train/mta/bla", "train/mta/dca", "train/mta/dca_top1", "train/loss_mta_bla"} <= set(header)


def _ddp_run(fabric: Fabric) -> dict[str, Any]:
    """Each rank starts from other weights (stack and heads) and sees other data; DDP must keep them equal."""
    torch.set_num_threads(1)
    rank = fabric.global_rank
    config = {**recipe.MTA_CONFIG, "seed": rank}  # the heads' own stream differs per rank as well
    model, optimizer, mta = recipe.setup(fabric, config=config, seed=rank)
    start = _heads(mta)  # after fabric.setup: rank 0's weights, broadcast
    recipe.train(fabric, model, optimizer, mta, steps=3)
    flat = torch.cat([p.detach().flatten() for p in model.module.parameters()])
    gathered = fabric.all_gather(flat)
    moved = [k for k, v in _heads(mta).items() if not torch.equal(v, start[k])]
    return {
        "ddp": isinstance(model._forward_module, DistributedDataParallel),
        "world_size": fabric.world_size,
        "identical": bool(torch.equal(gathered[0], gathered[1])),
        "num_parameters": flat.numel(),
        "heads_moved": len(moved) == len(start),
        "export_ok": recipe.export_bare(model)[1].ok,
    }


def test_two_processes_on_gloo_end_with_identical_parameters_and_trained_heads():
    fabric = Fabric(accelerator="cpu", devices=2, strategy="ddp_spawn")
    result = fabric.launch(_ddp_run)
    assert result["ddp"] and result["world_size"] == 2
    assert result["identical"] and result["num_parameters"] > 1000
    assert result["heads_moved"] and result["export_ok"]


def _bare_fabric_loop(steps: int) -> dict[str, torch.Tensor]:
    """The user's loop before MTA: the same stack, data, optimizer, and Fabric's own clipping."""
    fabric = Fabric(accelerator="cpu", devices=1)
    torch.manual_seed(0)
    net = recipe.TinyStack()
    model, optimizer = fabric.setup(net, torch.optim.AdamW(net.parameters(), lr=1e-2))
    for step in range(steps):
        batch = recipe.make_batch(step, 0)
        loss = recipe.task_loss(model(batch["x"]), batch)
        optimizer.zero_grad()
        fabric.backward(loss)
        fabric.clip_gradients(model, optimizer, max_norm=1.0)
        optimizer.step()
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


def test_zero_weights_train_bitwise_as_the_bare_fabric_loop():
    torch.set_num_threads(1)
    bare = _bare_fabric_loop(steps=5)
    fabric = Fabric(accelerator="cpu", devices=1)
    config = {"bla": {**recipe.MTA_CONFIG["bla"], "weight": 0.0}, "dca": {**recipe.MTA_CONFIG["dca"], "weight": 0.0}}
    model, optimizer, mta = recipe.setup(fabric, config=config)
    start = _heads(mta)
    recipe.train(fabric, model, optimizer, mta, steps=5)
    trained = inference_state_dict(model)
    assert list(trained) == list(bare)
    differ = [k for k, v in trained.items() if not torch.equal(v, bare[k])]
    assert differ == [], differ
    assert any(not torch.equal(v, start[k]) for k, v in _heads(mta).items())  # the heads did step (weight decay)


def test_the_recipe_runs_as_a_script(tmp_path, capsys):
    recipe.main(["--steps", "3", "--log-dir", str(tmp_path)])
    printed = capsys.readouterr().out
    assert "export: identical to the bare model" in printed and (tmp_path / "lightning_logs").is_dir()
