"""A third objective from a user module, with its own step input, counter and output field, trained by ``mta-train``.

The module (``examples/third_objective.py``) is copied to a folder of the user's (``tmp_path``) and named in
``imports``; nothing in ``core.py`` or ``config.py`` knows it. Its objective, ``gtrows``, penalises ``||W f||²``
of the caption head's box token ``f`` (one row per caption row), reads the step input ``gt_index`` (which GT
object each caption row is, -1 for padding; the reference stack offers it through ``MTAMixin.mta_step_inputs``),
counts the aligned rows with a GT object in its counter ``gtrows_rows`` and reports this step's count as its
output field ``gtrows_kept``. Every aligned row is a valid row and every valid row has a GT object, so its count
must equal the controller's ``num_objects`` on every step: a step input that reached the objective misaligned,
or not at all, breaks that.
"""

from __future__ import annotations

import csv
import shutil
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import open_dict

from mta_plugin.cli.train import run_train
from mta_plugin.errors import MTAConfigError
from mta_plugin.objectives import registered_objectives, unregister_objective

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "third_objective.py"

TINY = ["data.generate_if_missing.num_scenes=3", "data.generate_if_missing.samples_per_scene=2",
        "data.image_size=[96,54]", "trainer.max_epochs=1", "trainer.limit_train_batches=3",
        "trainer.limit_val_batches=1", "trainer.log_every_n_steps=1", "evaluate.bev_samples=0",
        "export.enabled=false", "mta.text_encoder.kind=hashing", "+mta.text_encoder.dim=32",
        "trainer.enable_progress_bar=false"]


@pytest.fixture
def user_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    folder = tmp_path / "user_code"
    folder.mkdir()
    shutil.copy(EXAMPLE, folder / "my_objective.py")  # the example, as a module of the user's own
    monkeypatch.syspath_prepend(str(folder))
    yield "my_objective"
    unregister_objective("gtrows")
    sys.modules.pop("my_objective", None)


def _cfg(tmp_path: Path, overrides: list[str]):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("train", overrides=TINY + overrides)
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / "run")
        cfg.data.data_root = str(tmp_path / "data")
        cfg.mta.text_cache_dir = str(tmp_path / "cache")
    return cfg


@pytest.mark.slow
def test_mta_train_imports_a_user_objective_and_trains_it(tmp_path, user_module):
    assert "gtrows" not in registered_objectives()
    results = run_train(_cfg(tmp_path, [f"imports=[{user_module}]",
                                        "+mta.gtrows.tap=stack.caption_head.box_proj"]))
    assert "gtrows" in registered_objectives()
    out = Path(results["output_dir"])
    with open(out / "logs" / "version_0" / "metrics.csv") as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("train/mta/gtrows_step")]
    assert len(rows) == results["global_step"] >= 2  # each step logs its loss term, metric and output field
    for row in rows:
        assert float(row["train/mta/gtrows_kept_step"]) == float(row["train/mta/num_objects_step"]) > 0
        assert float(row["train/mta/gtrows_norm_step"]) > 0
    stats = results["mta"]["stats"]  # its counter is saved with the controller's, in one dict
    assert stats["gtrows_rows"] == sum(int(float(r["train/mta/num_objects_step"])) for r in rows) > 0
    ckpt = torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)
    assert {"mta.gtrows.weight", "mta.gtrows.bias"} <= set(ckpt["state_dict"])
    assert ckpt["callbacks"]["MTACallback"]["stats"]["gtrows_rows"] == stats["gtrows_rows"]
    inference = torch.load(out / "checkpoints" / "inference.ckpt", weights_only=True)
    assert not any(k.startswith("mta.") for k in inference["state_dict"])


def test_imports_are_checked_before_any_work(tmp_path):
    from mta_plugin.cli._validate import validate_config

    with pytest.raises(MTAConfigError, match=r"`imports`.*`no_such_module_here` failed"):
        validate_config(_cfg(tmp_path, ["imports=[no_such_module_here]"]), "train")
    with pytest.raises(MTAConfigError, match=r"`imports` to list dotted module names"):
        validate_config(_cfg(tmp_path, ["imports=['not a module']"]), "train")
    # without its module, the section is an unknown key (the objective is not registered)
    with pytest.raises(MTAConfigError, match=r"Unknown key\(s\) \['gtrows'\] in `mta`"):
        validate_config(_cfg(tmp_path, ["+mta.gtrows.tap=stack.caption_head.box_proj"]), "train")
