"""Hostile inputs: each gives a named mta_plugin error or a counted, reported skip, and never a partial file.

Cases already covered elsewhere are not repeated here: malformed caption JSON (truncated, wrong types) in
``tests/data/test_data_captions.py``; NaN text targets under ``on_nonfinite`` in ``tests/core/test_mta.py``;
empty steps of the heads in ``tests/core``; truncated / altered / foreign-identity cache shards and the cache's
atomic writes in ``tests/text/test_text_cache.py``; a garbage checkpoint in ``tests/cli/test_train_cli.py``.

Decisions: a corrupt cache shard raises :class:`DataFormatError` naming the file by default, and is set aside
and re-encoded with an ``MTAWarning`` under ``CaptionEmbeddingCache(on_corrupt="reencode")`` (documented in
``mta_plugin.text.cache``); a corrupt precomputed-embeddings file or checkpoint always raises naming the file,
since there is nothing to recompute it from. Pickle is never unpickled unless the caller passes
``allow_pickle=True``.
"""

from __future__ import annotations

import ast
import json
import os
import pickle
import shutil
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import pytest
import torch

import mta_plugin
from mta_plugin import MTACallback
from mta_plugin.core import MTA, get_mta
from mta_plugin.data import CaptionTable, NuScenesCaptionDataModule, collate_caption_batch, read_info_file
from mta_plugin.data.nuscenes_reader import NuScenesReader
from mta_plugin.data.nuscenes_tables import NuScenesTables
from mta_plugin.data.synthetic import generate_synthetic_dataset
from mta_plugin.errors import DataFormatError, MTAWarning, NonFiniteLossError
from mta_plugin.text import HashingTextEncoder, PrecomputedTextEmbeddings
from tests.scale._scale_helpers import (
    REFERENCE_TINY,
    ReferenceScenes,
    ToyLit,
    ToyScenes,
    collate_toy,
    forward_hook_count,
    reference_mta_config,
    toy_mta_config,
)

VERSION = "v1.0-trainval"


# ------------------------------------------------------------------------------------------ data
@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two scenes of two samples, 64x36 images; tests copy it before breaking it."""
    info = generate_synthetic_dataset(tmp_path_factory.mktemp("hostile") / "nuscenes", num_scenes=2,
                                      samples_per_scene=2, image_size=(64, 36), seed=1, val_fraction=0.5)
    return info.root


@pytest.fixture
def dataset_copy(small_dataset: Path, tmp_path: Path) -> Path:
    target = tmp_path / "copy"
    shutil.copytree(small_dataset, target)
    return target


def _table(root: Path, name: str) -> Path:
    return root / VERSION / f"{name}.json"


def _rewrite(path: Path, edit) -> Any:
    data = json.loads(path.read_text())
    data = edit(data) or data
    path.write_text(json.dumps(data))  # json writes NaN / Infinity literals, as a careless exporter would
    return data


def test_unknown_caption_tokens_are_counted_and_reported(dataset_copy: Path) -> None:
    captions_path = dataset_copy / "final_caption_bbox_token.json"
    original = json.loads(captions_path.read_text())
    annotations = {r["token"] for r in json.loads(_table(dataset_copy, "sample_annotation").read_text())}
    bogus = {f"{i:032x}": {"final_caption": f"A ghost car number {i}."} for i in range(3)}
    assert not set(bogus) & annotations
    captions_path.write_text(json.dumps({**original, **bogus}))
    dm = NuScenesCaptionDataModule(dataset_copy, version=VERSION, image_size=(64, 36))
    with pytest.warns(MTAWarning, match=r"3 of \d+ caption records .* not in .*sample_annotation\.json") as info:
        dm.setup("fit")
    assert any(str(captions_path) in str(w.message) and "3 of" in str(w.message) for w in info)
    assert dm.caption_report == {"records": len(original) + 3, "unknown_tokens": 3}
    used = {c for split in ("train", "val") for c in dm.all_captions(split)}
    assert not {r["final_caption"] for r in bogus.values()} & used


def test_nan_or_inf_in_gt_boxes_of_the_tables_name_the_sample(dataset_copy: Path) -> None:
    path = _table(dataset_copy, "sample_annotation")
    records = _rewrite(path, lambda rs: [rs[0], {**rs[1], "translation": [float("nan"), 1.0, 2.0]}, *rs[2:]])
    with pytest.raises(DataFormatError, match="`translation` of record 1 .*finite") as info:
        NuScenesTables(dataset_copy, VERSION)
    message = str(info.value)
    assert str(path) in message and records[1]["token"] in message and records[1]["sample_token"] in message
    _rewrite(path, lambda rs: [rs[0], {**rs[1], "translation": [1.0, 2.0, 0.5], "size": [1.0, float("inf"), 1.0]},
                               *rs[2:]])
    with pytest.raises(DataFormatError, match="`size` of record 1 .*finite"):
        NuScenesTables(dataset_copy, VERSION)


def test_a_box_that_becomes_nan_in_the_reader_names_the_sample(dataset_copy: Path) -> None:
    # A zero quaternion is four finite numbers, yet it has no rotation: the ego-frame box would be NaN.
    records = _rewrite(_table(dataset_copy, "sample_annotation"),
                       lambda rs: [{**rs[0], "rotation": [0.0, 0.0, 0.0, 0.0]}, *rs[1:]])
    reader = NuScenesReader(NuScenesTables(dataset_copy, VERSION))
    with pytest.raises(DataFormatError, match="finite ego-frame boxes") as info, np.errstate(invalid="ignore"):
        reader.read()
    assert records[0]["sample_token"] in str(info.value) and records[0]["token"] in str(info.value)


def test_nan_gt_boxes_in_a_batch_name_the_sample() -> None:
    items = [ReferenceScenes([2, 3])[i] for i in range(2)]
    assert collate_caption_batch(items)["gt_boxes"][1].shape == (3, 9)
    items[1]["gt_boxes"][2, 4] = float("inf")
    with pytest.raises(DataFormatError, match=r"sample 'sample-0-1'.*row\(s\) \[2\].*ann-1-2"):
        collate_caption_batch(items)


def test_empty_scene_reads_collates_and_counts(dataset_copy: Path) -> None:
    scenes = json.loads(_table(dataset_copy, "scene").read_text())
    samples = json.loads(_table(dataset_copy, "sample").read_text())
    empty_scene = scenes[0]
    empty_samples = {s["token"] for s in samples if s["scene_token"] == empty_scene["token"]}
    kept = _rewrite(_table(dataset_copy, "sample_annotation"),
                    lambda rs: [r for r in rs if r["sample_token"] not in empty_samples])
    assert empty_samples and kept
    reader = NuScenesReader(NuScenesTables(dataset_copy, VERSION))
    records, report = reader.read([empty_scene["name"]])
    assert len(records) == len(empty_samples) and report.num_objects == 0
    assert all(r.boxes.shape == (0, 9) for r in records)
    from mta_plugin.data.dataset import NuScenesCaptionDataset

    dataset = NuScenesCaptionDataset(records, CaptionTable({}), image_size=(64, 36))
    batch = collate_caption_batch([dataset[i] for i in range(len(dataset))])
    assert [b.shape for b in batch["gt_boxes"]] == [(0, 9)] * len(records)
    assert batch["gt_captions"] == [[]] * len(records) and dataset.filter_stats.total == 0


def test_zero_captioned_objects_in_a_whole_batch_give_a_connected_zero(tmp_path: Path) -> None:
    from mta_plugin.reference import build_word_tokenizer
    from mta_plugin.reference.lit import ReferenceLitModule

    torch.manual_seed(0)
    scenes = ReferenceScenes([0, 0, 2])
    build_word_tokenizer(scenes.captions(), save_dir=tmp_path / "tokenizer")
    module = ReferenceLitModule(stack=REFERENCE_TINY, tokenizer=str(tmp_path / "tokenizer"))
    mta = MTA.attach(module, reference_mta_config(), probe=module.mta_probe_forward)
    batch = collate_caption_batch([scenes[0], scenes[1]])
    with mta.step():
        out = module.stack.forward_train(batch)
        targets = out.caption_targets
        assert not bool(targets["valid"].any())
        result = mta.compute(captions=targets["captions"], query_index=targets["query_index"],
                             caption_mask=targets["caption_mask"], valid=targets["valid"])
        total = out.losses["loss_det"] + out.losses["loss_lm"] + result.loss
        total.backward()
    assert result.loss.item() == 0.0 and result.num_objects == 0 and not result.skipped
    assert mta.stats["empty_steps"] == 1 and bool(torch.isfinite(total))
    for name, p in mta.heads.named_parameters():
        assert p.grad is not None and bool((p.grad == 0).all()), name
    stack_grads = [p.grad for p in module.stack.parameters() if p.grad is not None]
    assert stack_grads and all(bool(torch.isfinite(g).all()) for g in stack_grads)


# ---------------------------------------------------------------------------- non-finite outputs
class PoisonedLit(ToyLit):
    """The toy stack whose own loss uses only the box branch, so that poisoning ĉ or ô reaches MTA alone."""

    poisoned_steps: frozenset[int] = frozenset({1, 4})

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        out, _ = self.stack.forward_train(batch["x"], batch["query_index"], batch["tokens"])
        base = out["all_bbox_preds"].pow(2).mean()
        return base + self.mta_loss(captions=batch["captions"], query_index=batch["query_index"],
                                    caption_mask=batch["caption_mask"], valid=batch["valid"],
                                    batch_size=len(batch["x"]))


def _poison(module: PoisonedLit, target: str) -> None:
    """A hook that runs before MTA's (``prepend``) and turns the model's output non-finite on poisoned steps."""

    def hook(_module, _args, output):
        if module.trainer.global_step not in module.poisoned_steps:
            return None
        if target == "cls_scores":
            return {**output, "all_cls_scores": output["all_cls_scores"] + float("inf")}
        logits, hidden = output
        return logits * float("nan"), hidden

    where = module.stack.det_head if target == "cls_scores" else module.stack.caption_head.llm
    where.register_forward_hook(hook, prepend=True)


def _fit(module: pl.LightningModule, cfg: dict[str, Any], steps: int = 6) -> pl.Trainer:
    loader = torch.utils.data.DataLoader(ToyScenes(12, seed=5), batch_size=2, collate_fn=collate_toy)
    trainer = pl.Trainer(max_steps=steps, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, callbacks=[MTACallback(cfg)])
    trainer.fit(module, loader)
    return trainer


@pytest.mark.parametrize("target", ["cls_scores", "caption_logits"])
def test_nonfinite_model_outputs_are_skipped_counted_and_logged(target: str) -> None:
    torch.manual_seed(0)
    module = PoisonedLit(lr=0.05)
    _poison(module, target)
    cfg = toy_mta_config(text_encoder={"kind": "hashing", "dim": 16}, on_nonfinite="skip")
    trainer = _fit(module, cfg)
    mta = get_mta(module)
    assert mta.stats["skipped_nonfinite"] == len(PoisonedLit.poisoned_steps) and mta.stats["steps"] == 6
    assert trainer.callback_metrics["train/mta/skipped_nonfinite_step"].item() == len(PoisonedLit.poisoned_steps)
    assert all(bool(torch.isfinite(p).all()) for p in module.parameters())


def test_nonfinite_model_outputs_raise_a_named_error_and_leave_no_capture() -> None:
    torch.manual_seed(0)
    module = PoisonedLit()
    _poison(module, "cls_scores")
    with pytest.raises(NonFiniteLossError, match="on_nonfinite: skip"):
        _fit(module, toy_mta_config(text_encoder={"kind": "hashing", "dim": 16}))
    mta = get_mta(module)
    assert module.trainer.global_step == min(PoisonedLit.poisoned_steps)
    assert not mta.taps.armed and all(t.value is None for t in mta.taps)
    assert forward_hook_count(module) == len(mta.taps.taps) + 1  # MTA's taps and the test's own poison hook


# ----------------------------------------------------------------------- truncated / corrupt files
def test_truncated_checkpoint_names_the_file(tmp_path: Path) -> None:
    from mta_plugin.cli._load import load_checkpoint_file

    good = tmp_path / "good.ckpt"
    torch.save({"state_dict": {"w": torch.randn(64, 64)}, "hyper_parameters": {"a": 1}}, good)
    assert set(load_checkpoint_file(good)) == {"state_dict", "hyper_parameters"}
    data = good.read_bytes()
    for cut in (len(data) // 2, len(data) - 10, 100):
        bad = tmp_path / f"cut{cut}.ckpt"
        bad.write_bytes(data[:cut])
        with pytest.raises(DataFormatError, match=f"cut{cut}.ckpt"):
            load_checkpoint_file(bad)


class _Trap:
    """Unpickling this object creates the folder ``marker``: how a malicious pickle runs code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


def test_checkpoint_holding_code_is_refused_unless_pickle_is_allowed(tmp_path: Path) -> None:
    from mta_plugin.cli._load import load_checkpoint_file

    marker = tmp_path / "code-ran"
    path = tmp_path / "trap.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {}, "extra": _Trap(marker)}, path)
    with pytest.raises(DataFormatError, match="(?s)trap.ckpt.*allow_pickle=true"):
        load_checkpoint_file(path)
    assert not marker.exists()
    load_checkpoint_file(path, allow_pickle=True)  # the user's explicit choice: the file is unpickled
    assert marker.exists()


@pytest.mark.parametrize("suffix", [".npy", ".safetensors"])
def test_truncated_precomputed_embeddings_name_the_file(tmp_path: Path, suffix: str) -> None:
    from safetensors.torch import save_file

    matrix = torch.randn(6, 8)
    path = tmp_path / f"emb{suffix}"
    if suffix == ".npy":
        np.save(path, matrix.numpy())
    else:
        save_file({"embeddings": matrix}, str(path))
    (tmp_path / "captions.json").write_text(json.dumps([f"caption {i}" for i in range(6)]))
    assert torch.equal(PrecomputedTextEmbeddings(path).encode(["caption 2"]), matrix[2:3])
    path.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(DataFormatError, match=f"emb{suffix}"):
        PrecomputedTextEmbeddings(path)


def test_text_cache_of_another_encoder_is_not_reused_by_mta(tmp_path: Path) -> None:
    from mta_plugin.text import CaptionEmbeddingCache

    captions = ["a red car", "a parked bus"]
    first, second = HashingTextEncoder(dim=16, seed=0), HashingTextEncoder(dim=16, seed=1)
    CaptionEmbeddingCache(tmp_path / "cache", first).warm(captions, progress=False)
    model = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.Linear(16, 16))
    cfg = {"bla": {"tap": "{layer_index}", "layer": 2, "in_dim": 16}, "dca": {"enabled": False},
           "text_cache_dir": str(tmp_path / "cache")}
    mta = MTA.attach(model, cfg, text_encoder=second)
    got = mta.text(captions)
    assert torch.allclose(got, second.encode(captions)) and not torch.allclose(got, first.encode(captions))
    assert len(list((tmp_path / "cache").iterdir())) == 2  # one namespace per encoder identity


# --------------------------------------------------------------------------------- atomic writes
def _fail_midway(path: Path, *_args: Any, **_kwargs: Any) -> None:
    Path(path).write_bytes(b"half a file")
    raise RuntimeError("disk full")


def _writers(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> dict[str, Any]:
    """Each writer as ``name -> (target, call that fails midway)``."""
    from mta_plugin._fileio import atomic_write_json
    from mta_plugin.cli import _common
    from mta_plugin.cli._app import RUN_JSON
    from mta_plugin.export import export_onnx
    from mta_plugin.lightning import callback

    class Unserialisable:
        pass

    net = torch.nn.Linear(2, 2)

    def results() -> None:
        atomic_write_json(tmp_path / "results.json", {"a": list(range(5000)), "z": Unserialisable()}, **RUN_JSON)

    def onnx() -> None:
        monkeypatch.setattr(torch.onnx, "export", lambda _m, _a, f, **_k: _fail_midway(f))
        export_onnx(net, tmp_path / "model.onnx", torch.zeros(1, 2))

    def program() -> None:
        monkeypatch.setattr(torch.export, "save", lambda _ep, f, **_k: _fail_midway(f))
        _common.save_program_atomic(object(), tmp_path / "model.pt2")

    def inference_ckpt() -> None:
        monkeypatch.setattr(callback.torch, "save", lambda _obj, f, **_k: _fail_midway(f))
        callback.save_inference_checkpoint(net, tmp_path / "inference.ckpt")

    return {"results.json": results, "model.onnx": onnx, "model.pt2": program, "inference.ckpt": inference_ckpt}


@pytest.mark.parametrize("name", ["results.json", "model.onnx", "model.pt2", "inference.ckpt"])
def test_a_failure_midway_keeps_the_previous_file_and_leaves_no_partial_one(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / name
    target.write_bytes(b"previous complete content")
    with pytest.raises((RuntimeError, TypeError)):
        _writers(monkeypatch, tmp_path)[name]()
    assert target.read_bytes() == b"previous complete content"
    assert [p.name for p in tmp_path.iterdir()] == [name]


def test_results_json_is_strict_json_and_replaces_the_old_file(tmp_path: Path) -> None:
    from mta_plugin._fileio import atomic_write_json
    from mta_plugin.cli._app import RUN_JSON

    path = tmp_path / "results.json"
    path.write_text("old")
    atomic_write_json(path, {"mAP": float("nan"), "NDS": 0.5, "t": torch.tensor([1.0, float("inf")])}, **RUN_JSON)
    assert json.loads(path.read_text()) == {"mAP": None, "NDS": 0.5, "t": [1.0, None]}
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


# ------------------------------------------------------------------------------------------ pickle
def _info_payload(layout: str) -> dict[str, Any]:
    infos = [{"token": f"sample-{i}", "scene_token": "scene-a", "gt_boxes": np.zeros((2, 9), dtype=np.float32),
              "gt_names": np.array(["car", "bus"])} for i in range(3)]
    if layout == "mmdet3d<1.1":
        return {"infos": infos, "metadata": {"version": VERSION}}
    return {"data_list": infos, "metainfo": {"version": VERSION}}


@pytest.mark.parametrize("layout", ["mmdet3d<1.1", "mmdet3d>=1.1"])
def test_info_files_need_allow_pickle_and_then_rebuild_only_data(tmp_path: Path, layout: str) -> None:
    path = tmp_path / "nuscenes_infos_temporal_train.pkl"
    path.write_bytes(pickle.dumps(_info_payload(layout)))
    with pytest.raises(DataFormatError, match="Refusing to unpickle .*nuscenes_infos_temporal_train.pkl.*allow_pickle"):
        read_info_file(path)
    info = read_info_file(path, allow_pickle=True)
    assert info.sample_tokens == ["sample-0", "sample-1", "sample-2"] and info.metadata == {"version": VERSION}
    assert np.array_equal(info.infos[1]["gt_boxes"], np.zeros((2, 9), dtype=np.float32))


def test_info_files_asking_for_code_are_refused_even_when_pickle_is_allowed(tmp_path: Path) -> None:
    marker = tmp_path / "code-ran"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"infos": [{"token": "s", "x": _Trap(marker)}]}))
    with pytest.raises(DataFormatError, match=r"evil.pkl.*`(posix|os)\.mkdir`"):
        read_info_file(path, allow_pickle=True)
    assert not marker.exists()
    truncated = tmp_path / "cut.pkl"
    truncated.write_bytes(pickle.dumps(_info_payload("mmdet3d<1.1"))[:-30])
    with pytest.raises(DataFormatError, match="cut.pkl.*truncated"):
        read_info_file(truncated, allow_pickle=True)
    with pytest.raises(DataFormatError, match="`infos`.*`data_list`"):
        (tmp_path / "list.pkl").write_bytes(pickle.dumps([1, 2]))
        read_info_file(tmp_path / "list.pkl", allow_pickle=True)


def test_json_readers_refuse_pickle_files(dataset_copy: Path) -> None:
    marker = dataset_copy / "code-ran"
    trap = pickle.dumps({"x": _Trap(marker)})
    (dataset_copy / "final_caption_bbox_token.json").write_bytes(trap)  # a pickle behind a .json name
    with pytest.raises(DataFormatError, match="got a pickle file.*read_info_file"):
        CaptionTable.from_file(dataset_copy / "final_caption_bbox_token.json")
    (dataset_copy / "splits.pkl").write_bytes(trap)
    dm = NuScenesCaptionDataModule(dataset_copy, version=VERSION, splits_file="splits.pkl")
    with pytest.raises(DataFormatError, match="splits.pkl.*pickle"):
        dm.setup("fit")
    assert not marker.exists()


_DESERIALISERS = {"torch.load", "np.load", "numpy.load", "pickle.load", "pickle.loads", "pickle.Unpickler",
                  "joblib.load", "dill.load", "dill.loads", "cloudpickle.load", "cloudpickle.loads",
                  "pandas.read_pickle", "pd.read_pickle", "torch.jit.load"}


def _dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def test_every_deserialiser_in_the_package_is_safe_by_default() -> None:
    """``torch.load`` always passes ``weights_only`` (never a literal False), ``np.load`` ``allow_pickle=False``,
    and pickle itself is only used by the info-file reader's restricted unpickler."""
    root = Path(mta_plugin.__file__).parent
    found, problems = [], []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        where = path.relative_to(root).as_posix()
        for node in ast.walk(tree):
            name = _dotted(node.func) if isinstance(node, ast.Call) else ""
            if isinstance(node, ast.ClassDef):
                name = next((_dotted(b) for b in node.bases if _dotted(b) in _DESERIALISERS), "")
            if name not in _DESERIALISERS:
                continue
            found.append(f"{where}:{node.lineno}:{name}")
            keywords = {k.arg: k.value for k in getattr(node, "keywords", [])}
            if name == "torch.load":
                value = keywords.get("weights_only")
                if value is None or (isinstance(value, ast.Constant) and value.value is not True):
                    problems.append(f"{where}:{node.lineno} torch.load without weights_only=True (or a flag)")
            elif name in ("np.load", "numpy.load"):
                value = keywords.get("allow_pickle")
                if not (isinstance(value, ast.Constant) and value.value is False):
                    problems.append(f"{where}:{node.lineno} np.load without allow_pickle=False")
            elif where != "data/info_files.py":
                problems.append(f"{where}:{node.lineno} {name} outside the restricted info-file reader")
    assert problems == []
    assert any(f.startswith("cli/_load.py") and f.endswith("torch.load") for f in found), found
    assert any(f.startswith("text/precomputed.py") and f.endswith("np.load") for f in found), found
    assert any(f.startswith("data/info_files.py") for f in found), found
