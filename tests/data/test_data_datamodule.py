"""NuScenesCaptionDataModule: the batch contract, filters, statistics and generation."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.data import BATCH_KEYS, NuScenesCaptionDataModule
from mta_plugin.errors import DataFormatError, MTAConfigError, MTAWarning

pytestmark = pytest.mark.filterwarnings("ignore::mta_plugin.errors.MTAWarning")


def _dm(root: Path, **kwargs) -> NuScenesCaptionDataModule:
    return NuScenesCaptionDataModule(root, image_size=(64, 36), **kwargs)


def test_batch_contract(tiny_dataset) -> None:
    dm = _dm(tiny_dataset.root, batch_size=3)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert tuple(batch) == BATCH_KEYS
    b = 3
    assert batch["images"].shape == (b, 6, 3, 36, 64) and batch["images"].dtype == torch.float32
    assert 0.0 <= batch["images"].min() and batch["images"].max() <= 1.0
    assert batch["intrinsics"].shape == (b, 6, 3, 3) and batch["intrinsics"].dtype == torch.float32
    assert batch["cam2ego"].shape == (b, 6, 4, 4) and batch["cam2ego"].dtype == torch.float32
    for key in (
        "gt_boxes",
        "gt_labels",
        "gt_attributes",
        "gt_num_pts",
        "gt_captions",
        "ann_tokens",
        "scene_meta",
        "sample_tokens",
    ):
        assert isinstance(batch[key], list) and len(batch[key]) == b, key
    for i in range(b):
        n = len(batch["ann_tokens"][i])
        assert batch["gt_boxes"][i].shape == (n, 9) and batch["gt_boxes"][i].dtype == torch.float32
        for key in ("gt_labels", "gt_attributes", "gt_num_pts"):
            assert batch[key][i].shape == (n,) and batch[key][i].dtype == torch.int64
        assert len(batch["gt_captions"][i]) == n and all(
            isinstance(c, str) for c in batch["gt_captions"][i]
        )
        assert ((batch["gt_labels"][i] >= 0) & (batch["gt_labels"][i] < 10)).all()
        assert ((batch["gt_attributes"][i] >= -1) & (batch["gt_attributes"][i] < 8)).all()
        assert (batch["gt_num_pts"][i] > 0).all()
        assert set(batch["scene_meta"][i]) == {
            "scene_token",
            "scene_name",
            "description",
            "weather",
            "time_of_day",
        }
    assert all(isinstance(t, str) and len(t) == 32 for t in batch["sample_tokens"])


def test_values_match_the_generator(tiny_dataset) -> None:
    dm = _dm(tiny_dataset.root, batch_size=4, shuffle=False)
    for batch in dm.val_dataloader():
        for i, tokens in enumerate(batch["ann_tokens"]):
            for j, token in enumerate(tokens):
                truth = tiny_dataset.annotations[token]
                assert truth.sample_token == batch["sample_tokens"][i]
                np.testing.assert_allclose(
                    batch["gt_boxes"][i][j, :6].numpy(), truth.box[:6], atol=1e-4
                )
                assert int(batch["gt_num_pts"][i][j]) == truth.num_lidar_pts + truth.num_radar_pts
                assert DETECTION_CLASSES[int(batch["gt_labels"][i][j])] == truth.detection


def test_resize_rescales_intrinsics(tiny_dataset) -> None:
    small = _dm(tiny_dataset.root, shuffle=False).dataset("train")[0]
    big = NuScenesCaptionDataModule(tiny_dataset.root, image_size=(128, 54)).dataset("train")[0]
    assert big["images"].shape == (6, 3, 54, 128)
    expected = small["intrinsics"].clone()
    expected[:, 0] *= 2.0
    expected[:, 1] *= 1.5
    torch.testing.assert_close(big["intrinsics"], expected)
    torch.testing.assert_close(big["cam2ego"], small["cam2ego"])


def test_downsizing_jpeg_images(tiny_dataset) -> None:
    small = _dm(tiny_dataset.root, shuffle=False).dataset("train")[0]
    half = NuScenesCaptionDataModule(tiny_dataset.root, image_size=(32, 18)).dataset("train")[0]
    assert half["images"].shape == (6, 3, 18, 32)
    torch.testing.assert_close(half["intrinsics"][:, :2], small["intrinsics"][:, :2] / 2)
    # Same picture at half the size: block means of the full image are close to the half image.
    pooled = torch.nn.functional.avg_pool2d(small["images"], 2)
    assert (pooled - half["images"]).abs().mean() < 0.05


def test_filters_are_counted(tiny_dataset) -> None:
    ds = _dm(tiny_dataset.root).dataset("train")
    train = set(json.loads((tiny_dataset.root / "splits.json").read_text())["train"])
    sample_scene = {s.token: s.scene_name for s in ds.samples}
    objects = [
        a
        for a in tiny_dataset.annotations.values()
        if a.detection is not None and sample_scene.get(a.sample_token) in train
    ]
    no_points = [
        a
        for a in objects
        if a.num_lidar_pts + a.num_radar_pts == 0
        and abs(a.box[0]) <= 51.2
        and abs(a.box[1]) <= 51.2
    ]
    stats = ds.filter_stats
    assert stats.total == len(objects)
    assert stats.no_points == len(no_points) > 0
    assert stats.kept == stats.total - stats.no_points - stats.out_of_range
    # A narrow range drops more, counted as out of range; kept boxes lie inside it.
    narrow = _dm(tiny_dataset.root, point_cloud_range=(-20, -10, -5, 20, 10, 3)).dataset("train")
    assert narrow.filter_stats.out_of_range > stats.out_of_range
    for i in range(len(narrow)):
        boxes = narrow[i]["gt_boxes"]
        assert ((boxes[:, 0].abs() <= 20) & (boxes[:, 1].abs() <= 10)).all()


def test_max_objects_keeps_the_nearest(tiny_dataset) -> None:
    full = _dm(tiny_dataset.root, shuffle=False).dataset("train")
    capped = _dm(tiny_dataset.root, max_objects=2, shuffle=False).dataset("train")
    assert capped.filter_stats.over_max_objects > 0
    for i in range(len(full)):
        all_boxes, kept = full[i]["gt_boxes"], capped[i]["gt_boxes"]
        assert len(kept) == min(2, len(all_boxes))
        if len(kept):
            dist = torch.hypot(all_boxes[:, 0], all_boxes[:, 1]).sort().values[: len(kept)]
            torch.testing.assert_close(torch.hypot(kept[:, 0], kept[:, 1]).sort().values, dist)


def test_class_frequencies_and_all_captions(tiny_dataset) -> None:
    dm = _dm(tiny_dataset.root)
    freqs = dm.class_frequencies()
    assert list(freqs) == list(DETECTION_CLASSES)
    counted = dict.fromkeys(DETECTION_CLASSES, 0)
    captions = []
    ds = dm.dataset("train")
    for i in range(len(ds)):
        item = ds[i]
        for label in item["gt_labels"].tolist():
            counted[DETECTION_CLASSES[label]] += 1
        captions.extend(item["gt_captions"])
    assert freqs == counted
    assert dm.all_captions("train") == list(dict.fromkeys(captions))
    assert "The object is ignored" in dm.all_captions("train")  # missing_caption_fraction > 0


def test_generate_if_missing_from_nothing(tmp_path: Path) -> None:
    root = tmp_path / "fresh" / "nuscenes"
    with pytest.raises(DataFormatError, match="generate_if_missing"):
        _dm(root).setup("fit")
    dm = _dm(root, generate_if_missing={"num_scenes": 2, "samples_per_scene": 2, "seed": 1})
    dm.setup("fit")
    assert (root / "v1.0-trainval" / "sample.json").is_file()
    assert len(dm.dataset("train")) + len(dm.dataset("val")) == 4
    with open(next((root / "samples" / "CAM_FRONT").iterdir()), "rb") as f:
        from PIL import Image

        assert Image.open(f).size == (64, 36)  # generator used the datamodule's image size
    # Second time: the dataset is there and is not regenerated.
    stamp = (root / "v1.0-trainval" / "sample.json").stat().st_mtime_ns
    _dm(root, generate_if_missing={"num_scenes": 5}).setup("fit")
    assert (root / "v1.0-trainval" / "sample.json").stat().st_mtime_ns == stamp


def test_hydra_instantiation_with_omegaconf_values(tmp_path: Path) -> None:
    cfg = OmegaConf.create(
        {
            "_target_": "mta_plugin.data.NuScenesCaptionDataModule",
            "data_root": str(tmp_path / "h"),
            "image_size": [64, 36],
            "batch_size": 2,
            "point_cloud_range": [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0],
            "generate_if_missing": {"num_scenes": 2, "samples_per_scene": 1},
        }
    )
    dm = instantiate(cfg)
    assert isinstance(dm, NuScenesCaptionDataModule) and dm.image_size == (64, 36)
    batch = next(iter(dm.train_dataloader()))
    assert batch["images"].shape[-2:] == (36, 64)


def test_worker_processes(tiny_dataset) -> None:
    dm = _dm(tiny_dataset.root, batch_size=2, num_workers=1, shuffle=False)
    loader = dm.val_dataloader()
    batches = list(loader)
    assert sum(len(b["sample_tokens"]) for b in batches) == len(dm.dataset("val"))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"image_size": (64,)}, "`image_size`"),
        ({"batch_size": 0}, "`batch_size`"),
        ({"num_workers": -1}, "`num_workers`"),
        ({"max_objects": 0}, "`max_objects`"),
        ({"point_cloud_range": (1, 0, 0, 0, 1, 1)}, "`point_cloud_range`"),
        ({"generate_if_missing": ["num_scenes"]}, "`generate_if_missing` to be a mapping"),
        ({"generate_if_missing": {"version": "v1.0-mini"}}, "not to set `version`"),
        ({"fallback_caption": ""}, "`fallback_caption`"),
    ],
)
def test_bad_arguments(tmp_path: Path, kwargs: dict, match: str) -> None:
    with pytest.raises(MTAConfigError, match=match):
        NuScenesCaptionDataModule(tmp_path, **kwargs)


def test_unknown_split_and_unknown_scenes(tiny_copy: Path) -> None:
    splits = json.loads((tiny_copy / "splits.json").read_text())
    splits["val"].append("scene-9999")
    (tiny_copy / "splits.json").write_text(json.dumps(splits))
    dm = _dm(tiny_copy)
    with pytest.raises(DataFormatError, match="split 'test2'"):
        dm.dataset("test2")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dm.dataset("val")
    assert any(
        issubclass(w.category, MTAWarning) and "scene-9999" in str(w.message) for w in caught
    )


def test_missing_image_names_the_file(tiny_copy: Path) -> None:
    image = next((tiny_copy / "samples" / "CAM_BACK").iterdir())
    image.unlink()
    ds = _dm(tiny_copy).dataset("train")
    with pytest.raises(DataFormatError, match="CAM_BACK"):
        for i in range(len(ds)):
            ds[i]


@pytest.mark.filterwarnings("ignore:.*LeafSpec")
def test_lightning_trainer_runs_prepare_setup_and_loaders(tmp_path: Path) -> None:
    import lightning as L

    class Probe(L.LightningModule):
        def __init__(self) -> None:
            super().__init__()
            self.layer = torch.nn.Linear(3, 1)
            self.seen: list[str] = []

        def training_step(self, batch, batch_idx):
            self.seen.extend(batch["sample_tokens"])
            return self.layer(batch["images"].mean(dim=(-1, -2))).mean()

        def validation_step(self, batch, batch_idx):
            self.seen.extend(batch["sample_tokens"])

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    dm = _dm(
        tmp_path / "lit",
        batch_size=2,
        generate_if_missing={"num_scenes": 2, "samples_per_scene": 2},
    )
    model = Probe()
    trainer = L.Trainer(
        max_epochs=1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        default_root_dir=tmp_path,
    )
    trainer.fit(model, datamodule=dm)
    assert len(model.seen) == 4  # 2 scenes x 2 samples: train + val
    assert dm.hparams["generate_if_missing"] == {"num_scenes": 2, "samples_per_scene": 2}
