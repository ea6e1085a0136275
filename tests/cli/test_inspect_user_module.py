"""`mta-inspect` on a user's own LightningModule and datamodule, chosen from a config dir on `hydra.searchpath`."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from omegaconf import open_dict

from mta_plugin.cli._common import build_model
from mta_plugin.cli.inspect import run_inspect


def _user_configs(root: Path, module: str) -> Path:
    """conf/model/user.yaml and conf/data/user.yaml, as a user keeps them next to their code."""
    (root / "model").mkdir(parents=True)
    (root / "data").mkdir()
    (root / "model" / "user.yaml").write_text(
        f"_target_: tests.cli._user_lightning.{module}\nwidth: 8\nnum_classes: 3\n")
    (root / "data" / "user.yaml").write_text("_target_: tests.cli._user_lightning.TinyUserDataModule\nbatch_size: 5\n")
    return root


def _cfg(tmp_path: Path, module: str, overrides: tuple[str, ...] = ()):
    conf = _user_configs(tmp_path / "conf", module)
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        cfg = compose("inspect", overrides=[f"hydra.searchpath=[file://{conf}]", "model=user", "data=user",
                                            *overrides])
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / "out")
    return cfg


def test_training_step_of_a_user_module_lists_its_paths_with_shapes(tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        table = run_inspect(_cfg(tmp_path, "TinyUserModule"))
    rows = {line.split()[0]: line for line in table.splitlines()[2:] if line.strip()}
    for path, shape in (("encoder", "Tensor(5, 8)"), ("blocks.0", "Tensor(5, 8)"), ("blocks.1", "Tensor(5, 8)"),
                        ("classifier", "Tensor(5, 3)")):
        assert shape in rows[path], rows.get(path)
    assert not [w for w in caught if "self.log" in str(w.message)]  # Lightning's no-trainer warning, silenced
    assert not (tmp_path / "out" / "tokenizer").exists()  # no reference-only argument was prepared or passed


def test_mta_probe_forward_wins_over_training_step(tmp_path):
    table = run_inspect(_cfg(tmp_path, "ProbedUserModule", ("filter=blocks",)))
    assert "Tensor(2, 8)" in table and "Tensor(5, 8)" not in table  # the probe's 2 rows, not the batch's 5
    assert "classifier" not in table


def test_reference_only_arguments_go_only_to_targets_that_name_them(tmp_path):
    from mta_plugin.cli._common import build_datamodule

    cfg = _cfg(tmp_path, "TinyUserModule")
    module = build_model(cfg, build_datamodule(cfg), tmp_path / "out")
    assert dict(module.hparams) == {"width": 8, "num_classes": 3, "lr": 1e-3}
    with open_dict(cfg):
        cfg.model.tokenizer = "x"  # a key the target does not take: named by the validator, not passed silently
    from mta_plugin.errors import MTAConfigError

    with pytest.raises(MTAConfigError, match=r"`model.tokenizer`"):
        run_inspect(cfg)
