"""`logger=wandb` and `logger=mlflow`: a tiny `mta-train` run writes the MTA scalars into each logger's own files.

Both run without network: wandb offline (``offline-run-*`` folder), MLflow's local file store (``mlruns``).
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest

from mta_plugin.cli._validate import validate_config
from mta_plugin.cli.train import run_train
from mta_plugin.errors import MTAConfigError
from tests.cli.test_train_cli import TINY, _cfg, _strings

FAST = ["export.enabled=false", "evaluate.bev_samples=0", "trainer.limit_train_batches=2"]
MTA_SCALARS = ("train/mta/bla", "train/mta/dca", "train/mta/bla_cosine", "train/mta/dca_top1")


def _run(tmp_path: Path, logger: str) -> dict:
    overrides = [*TINY, f"logger={logger}", *FAST, f"mta.text_cache_dir={tmp_path / 'cache'}"]
    return run_train(_cfg(tmp_path, overrides=overrides))


def _stored_logger_node(results: dict) -> dict:
    """The `logger` node of the run config stored in last.ckpt, after checking it names no path into the run."""
    import torch

    from mta_plugin.cli._load import RUN_CONFIG_KEY

    out = results["output_dir"]
    stored = torch.load(Path(out) / "checkpoints" / "last.ckpt", weights_only=True)[RUN_CONFIG_KEY]
    assert [s for s in _strings(stored) if out in s] == []  # a copied run folder must not point back here
    return stored["logger"]


def _has_every_scalar(keys: set[str]) -> list[str]:
    """The MTA scalars without any logged key (Lightning logs `x` as `x_step` and `x_epoch`)."""
    return [name for name in MTA_SCALARS if not any(k == name or k.startswith(name + "_") for k in keys)]


def test_both_logger_files_validate_against_their_targets(tmp_path):
    targets = {"wandb": "lightning.pytorch.loggers.WandbLogger",
               "mlflow": "mta_plugin.lightning.loggers.MTAMLFlowLogger"}
    for name, target in targets.items():
        plain = validate_config(_cfg(tmp_path, overrides=[f"logger={name}"]), "train")
        assert plain["logger"]["_target_"] == target
    with pytest.raises(MTAConfigError, match=r"`logger.experment_name`.*did you mean `logger.experiment_name`"):
        validate_config(_cfg(tmp_path, overrides=["logger=mlflow", "+logger.experment_name=x"]), "train")


def test_mlflow_metric_names_are_storable_in_the_file_store(tmp_path, monkeypatch):
    pytest.importorskip("mlflow")
    from mta_plugin.lightning.loggers import MTAMLFlowLogger

    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    logger = MTAMLFlowLogger(tracking_uri=f"file:{tmp_path}/mlruns")
    assert [logger._storable(k) for k in ("val/mAP", "val/mAP/rare", "val/mAP/rare/x", "a/b", "a")] == [
        "val/mAP", "val/mAP_rare", "val/mAP_rare_x", "a/b", "a/value"]


def _wandb_history(path: Path) -> dict[str, list[float]]:
    """Every history value of an offline run file (``run-<id>.wandb``), by key, in logging order.

    wandb 0.32 writes no ``files/wandb-summary.json`` for an offline run and has no Python reader of its run
    file any more; the file is a LevelDB-style log (7-byte file header ``:W&B`` 0xBEE1 v0; 32 KiB blocks of
    chunks, each ``<crc32 u32, length u16, type u8>``, type 1 full, 2 first, 3 middle, 4 last) of
    ``wandb_internal_pb2.Record`` messages.
    """
    from wandb.proto import wandb_internal_pb2

    data, block, pos, pending, history = path.read_bytes(), 32768, 7, b"", {}
    assert data[:4] == b":W&B"
    while pos + 7 <= len(data):
        left = block - pos % block
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7]) if left >= 7 else (0, 0, 0)
        if length == 0 and kind == 0:  # the zero padding at the end of a block
            pos += left
            continue
        pending += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            record = wandb_internal_pb2.Record.FromString(pending)
            pending = b""
            for item in record.history.item if record.WhichOneof("record_type") == "history" else ():
                history.setdefault(item.key or "/".join(item.nested_key), []).append(json.loads(item.value_json))
    return history


def test_wandb_offline_run_holds_the_mta_scalars(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.delenv("WANDB_MODE", raising=False)  # offline comes from conf/logger/wandb.yaml alone
    results = _run(tmp_path, "wandb")
    (run,) = (Path(results["output_dir"]) / "wandb").glob("offline-run-*/run-*.wandb")  # what `wandb sync` sends
    history = _wandb_history(run)
    assert _has_every_scalar(set(history)) == []
    assert all(math.isfinite(v) for name in MTA_SCALARS for v in history[f"{name}_epoch"])
    (nds,) = history["val/NDS"]  # the after-fit evaluation
    assert nds == pytest.approx(results["metrics"]["NDS"], abs=1e-6)
    assert _stored_logger_node(results)["save_dir"] == "${paths.output_dir}"
    import wandb

    assert wandb.run is None  # finished at the end of mta-train: a multirun's next job starts its own run


def test_mlflow_file_store_holds_the_mta_scalars(tmp_path, monkeypatch):
    pytest.importorskip("mlflow")
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)  # mta-train sets it for the file store
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    results = _run(tmp_path, "mlflow")
    (metrics,) = (Path(results["output_dir"]) / "mlruns").glob("*/*/metrics")  # <experiment>/<run>/metrics
    keys = {str(p.relative_to(metrics)) for p in metrics.rglob("*") if p.is_file()}
    assert _has_every_scalar(keys) == []
    _, value, step = (metrics / "train" / "mta" / "bla_epoch").read_text().splitlines()[-1].split()
    assert math.isfinite(float(value)) and int(step) == results["global_step"] - 1  # "<time> <value> <step>"
    assert (metrics / "val" / "mAP_rare").is_file() and (metrics / "val" / "CIDEr_at_0.5").is_file()
    assert _stored_logger_node(results)["tracking_uri"] == "file:${paths.output_dir}/mlruns"
    final = (metrics / "val" / "NDS").read_text().split()
    assert float(final[1]) == pytest.approx(results["metrics"]["NDS"], abs=1e-6)
