"""The synthetic database and the submission file read by nuscenes-devkit 1.2.0's own code.

nuscenes-devkit is the independent reference here: its ``NuScenes`` opens the synthetic
database, its ``MapMask`` reads the masks, and its file-based ``DetectionEval`` scores the
submission file that ``mta-eval`` writes; its mAP and NDS must equal the package's.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mta_plugin.data import NuScenesCaptionDataModule
from mta_plugin.data.submission import SUBMISSION_FILE, NuScenesSubmission, sample_results
from mta_plugin.data.synthetic import generate_synthetic_dataset
from mta_plugin.data.synthetic.official_scenes import official_scene_names
from mta_plugin.errors import DataFormatError, MTAConfigError
from mta_plugin.metrics import NuScenesDetection
from mta_plugin.reference.evaluation import evaluate_module

nuscenes = pytest.importorskip("nuscenes")
from nuscenes import NuScenes  # noqa: E402
from nuscenes.eval.detection.config import config_factory  # noqa: E402
from nuscenes.eval.detection.evaluate import DetectionEval  # noqa: E402
from nuscenes.utils.splits import create_splits_scenes  # noqa: E402

VERSION = "v1.0-trainval"


@pytest.fixture(scope="module")
def eval_dataset(tmp_path_factory: pytest.TempPathFactory):
    """Six scenes, half of them val (9 val samples), all ten classes likely present."""
    return generate_synthetic_dataset(
        tmp_path_factory.mktemp("devkit") / "nuscenes",
        num_scenes=6,
        samples_per_scene=3,
        image_size=(64, 36),
        seed=11,
        val_fraction=0.5,
        objects_per_scene=(14, 20),
    )


@pytest.fixture(scope="module")
def nusc(eval_dataset) -> NuScenes:
    return NuScenes(VERSION, str(eval_dataset.root), verbose=False)


@pytest.mark.parametrize("split", ["train", "val", "mini_train", "mini_val"])
def test_official_scene_names_equal_the_devkit_splits(split: str) -> None:
    assert official_scene_names(split) == sorted(create_splits_scenes()[split])


def test_scenes_are_named_after_the_official_split_of_their_synthetic_split(eval_dataset) -> None:
    official = create_splits_scenes()
    assert set(eval_dataset.splits["val"]) <= set(official["val"])
    assert set(eval_dataset.splits["train"]) <= set(official["train"])
    assert eval_dataset.splits["val"] == official_scene_names("val")[: len(eval_dataset.splits["val"])]


def test_mini_version_uses_mini_names_and_refuses_more_scenes_than_it_has(tmp_path: Path) -> None:
    info = generate_synthetic_dataset(tmp_path / "mini", num_scenes=3, samples_per_scene=1,
                                      image_size=(16, 16), version="v1.0-mini", val_fraction=0.34)
    official = create_splits_scenes()
    assert info.splits["val"] and set(info.splits["val"]) <= set(official["mini_val"])
    assert set(info.splits["train"]) <= set(official["mini_train"])
    with pytest.raises(MTAConfigError, match=r"at most 8 train scenes for version 'v1.0-mini'.*got 10"):
        generate_synthetic_dataset(tmp_path / "big", num_scenes=20, samples_per_scene=1,
                                   image_size=(16, 16), version="v1.0-mini", val_fraction=0.5)
    assert not (tmp_path / "big").exists()


def test_devkit_opens_the_database_with_every_table(nusc: NuScenes, eval_dataset) -> None:
    tables = eval_dataset.root / VERSION
    for name in nusc.table_names:
        assert len(getattr(nusc, name)) == len(json.loads((tables / f"{name}.json").read_text())), name
    assert len(nusc.sample) == eval_dataset.num_samples
    assert {m["category"] for m in nusc.map} == {"semantic_prior"}
    assert sorted(t for m in nusc.map for t in m["log_tokens"]) == sorted(log["token"] for log in nusc.log)
    sample = nusc.sample[0]
    assert len(sample["data"]) == 7 and sample["anns"]  # six cameras and LIDAR_TOP, annotations
    ann = nusc.get("sample_annotation", sample["anns"][0])
    assert ann["token"] in eval_dataset.annotations and ann["category_name"]


def test_devkit_map_mask_covers_every_ego_pose_of_its_location(nusc: NuScenes) -> None:
    # One location: the devkit decodes a whole 0.1 m mask (about 15,000 pixels square) per map.
    for log in nusc.log[:1]:
        mask = nusc.get("map", log["map_token"])["mask"]
        scenes = [s for s in nusc.scene if s["log_token"] == log["token"]]
        poses = []
        for scene in scenes:
            token = scene["first_sample_token"]
            while token:
                sample = nusc.get("sample", token)
                lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
                poses.append(nusc.get("ego_pose", lidar["ego_pose_token"])["translation"][:2])
                token = sample["next"]
        xy = np.array(poses)
        assert mask.is_on_mask(xy[:, 0], xy[:, 1]).all()
        assert not mask.is_on_mask(xy[:, 0] + 30.0, xy[:, 1] + 30.0).any()  # 30 m off the road


class _NoisyDetector(torch.nn.Module):
    """Ground truth with position, size, heading and velocity noise, wrong labels, false positives."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        self.rng = np.random.default_rng(seed)

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    def build_metrics(self) -> dict:
        return {"detection": NuScenesDetection()}

    def predict_batch(self, batch: dict) -> list[dict]:
        return [self._predict(boxes.double().numpy(), labels.numpy())
                for boxes, labels in zip(batch["gt_boxes"], batch["gt_labels"], strict=True)]

    def _predict(self, gt: np.ndarray, gt_labels: np.ndarray) -> dict:
        rng = self.rng
        n, extra = len(gt), int(rng.integers(3, 12))
        boxes = np.concatenate([gt, np.zeros((extra, 9))])
        boxes[:n, :2] += rng.normal(0.0, 0.8, (n, 2))
        boxes[:n, 3:6] *= rng.uniform(0.8, 1.2, (n, 3))
        boxes[:n, 6] += rng.normal(0.0, 0.4, n)
        boxes[:n, 7:9] += rng.normal(0.0, 0.6, (n, 2))
        boxes[n:, :2] = rng.uniform(-55.0, 55.0, (extra, 2))
        boxes[n:, 2] = rng.uniform(0.0, 1.5, extra)
        boxes[n:, 3:6] = rng.uniform(0.5, 4.0, (extra, 3))
        boxes[n:, 6] = rng.uniform(-np.pi, np.pi, extra)
        boxes[n:, 7:9] = rng.normal(0.0, 2.0, (extra, 2))
        labels = rng.integers(0, 10, n + extra)
        right = rng.random(n) < 0.85  # 15 % of the true objects get a random class
        labels[:n][right] = gt_labels[right]
        return {
            "boxes": torch.from_numpy(boxes.astype(np.float32)),
            "scores": torch.from_numpy(rng.uniform(0.0, 1.0, n + extra).astype(np.float32)),
            "labels": torch.from_numpy(labels),
            "attributes": torch.from_numpy(rng.integers(-1, 8, n + extra)),
            "captions": [""] * (n + extra),
        }


def test_devkit_detection_eval_on_the_submission_file_equals_mta_eval(eval_dataset, nusc, tmp_path) -> None:
    dm = NuScenesCaptionDataModule(eval_dataset.root, image_size=(64, 36), batch_size=4, shuffle=False)
    loader = dm.val_dataloader()
    submission = NuScenesSubmission.from_records(loader.dataset.samples)
    ours = evaluate_module(_NoisyDetector(0), loader, progress=False, on_prediction=submission.add).metrics
    path = submission.write(tmp_path / SUBMISSION_FILE)

    devkit = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(path), "val", str(tmp_path / "devkit"),
                           verbose=False)
    metrics, _ = devkit.evaluate()
    assert len(devkit.gt_boxes.sample_tokens) == len(loader.dataset) == 9
    assert sum(len(b) for b in devkit.gt_boxes.boxes.values()) > 60
    assert 0.1 < ours["mAP"] < 0.9  # neither trivial nor perfect (measured: 0.2066)
    assert ours["mAP"] == pytest.approx(metrics.mean_ap, abs=1e-9)
    for name in ("car", "pedestrian", "barrier"):
        assert ours[f"AP/{name}"] == pytest.approx(metrics.mean_dist_aps[name], abs=1e-9)
    # TP errors: the package scores float32 ground truth (the dataset's `gt_boxes`), the devkit
    # the float64 tables, so the errors (and NDS) agree to float32 round-off only.
    assert ours["NDS"] == pytest.approx(metrics.nd_score, abs=1e-7)  # measured: 1.8e-9
    for key, devkit_key in (("mATE", "trans_err"), ("mASE", "scale_err"), ("mAOE", "orient_err"),
                            ("mAVE", "vel_err"), ("mAAE", "attr_err")):
        assert ours[key] == pytest.approx(metrics.tp_errors[devkit_key], abs=1e-6), key


def test_submission_boxes_are_global_and_round_trip_through_the_reader(eval_dataset) -> None:
    dm = NuScenesCaptionDataModule(eval_dataset.root, image_size=(64, 36))
    record = dm.dataset("val").samples[0]
    results = sample_results(record.token, {"boxes": record.boxes, "scores": np.ones(len(record.boxes)),
                                            "labels": record.labels, "attributes": record.attributes},
                             record.global_from_ego)
    tables = json.loads((eval_dataset.root / VERSION / "sample_annotation.json").read_text())
    by_token = {a["token"]: a for a in tables}
    for ann_token, result in zip(record.ann_tokens, results, strict=True):
        ann = by_token[ann_token]
        np.testing.assert_allclose(result["translation"], ann["translation"], atol=1e-9)
        np.testing.assert_allclose(result["size"], ann["size"], atol=1e-12)
        # same rotation up to the quaternion's sign
        assert abs(abs(np.dot(result["rotation"], ann["rotation"])) - 1.0) < 1e-12


def test_submission_refuses_bad_input_naming_it() -> None:
    pose = np.eye(4)
    good = {"boxes": np.array([[1.0, 0, 0, 1, 1, 1, 0, 0, 0]]), "scores": np.array([0.5]), "labels": np.array([0])}
    with pytest.raises(DataFormatError, match=r"sample 's0'.*\[K, 9\]"):
        sample_results("s0", {**good, "boxes": np.zeros((1, 7))}, pose)
    with pytest.raises(DataFormatError, match="finite boxes and scores"):
        sample_results("s0", {**good, "scores": np.array([np.nan])}, pose)
    with pytest.raises(DataFormatError, match="labels"):
        sample_results("s0", {**good, "labels": np.array([10])}, pose)
    with pytest.raises(DataFormatError, match="at most 500 boxes"):
        sample_results("s0", {"boxes": np.tile(good["boxes"], (501, 1)), "scores": np.ones(501),
                              "labels": np.zeros(501, dtype=int)}, pose)
    with pytest.raises(DataFormatError, match="ego pose of sample 's0'"):
        sample_results("s0", good, np.ones((4, 4)))
    sub = NuScenesSubmission({"s0": pose, "s1": pose})
    sub.add("s0", good)
    with pytest.raises(DataFormatError, match="twice"):
        sub.add("s0", good)
    with pytest.raises(DataFormatError, match="unknown sample_token 'zz'"):
        sub.add("zz", good)
    with pytest.raises(DataFormatError, match="none for 1 .*'s1'"):
        sub.write(Path("/nonexistent/never-written.json"))
    with pytest.raises(DataFormatError, match="`meta`"):
        NuScenesSubmission({}, meta={"use_camera": "yes"})


def test_on_the_same_float64_boxes_devkit_and_package_agree_to_round_off(eval_dataset, nusc, tmp_path) -> None:
    """The ego -> global move is exact: fed the tables' float64 boxes, the two agree to 1e-12."""
    from mta_plugin.metrics.functional import nuscenes_detection

    dm = NuScenesCaptionDataModule(eval_dataset.root, image_size=(64, 36))
    records = dm.dataset("val").samples
    detector = _NoisyDetector(1)
    preds, targets = [], []
    for record in records:
        pred = detector._predict(record.boxes, record.labels)
        preds.append({**pred, "boxes": pred["boxes"].double()})
        targets.append({"boxes": record.boxes, "labels": record.labels, "attributes": record.attributes,
                        "num_pts": record.num_lidar_pts + record.num_radar_pts})
    submission = NuScenesSubmission.from_records(records)
    for record, pred in zip(records, preds, strict=True):
        submission.add(record.token, pred)
    path = submission.write(tmp_path / SUBMISSION_FILE)
    metrics, _ = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(path), "val",
                               str(tmp_path / "devkit"), verbose=False).evaluate()
    ours = nuscenes_detection(preds, targets)
    assert ours["mAP"] == pytest.approx(metrics.mean_ap, abs=1e-12)
    assert ours["NDS"] == pytest.approx(metrics.nd_score, abs=1e-12)
    assert ours["mATE"] == pytest.approx(metrics.tp_errors["trans_err"], abs=1e-12)
