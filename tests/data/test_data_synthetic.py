"""The synthetic generator writes the real formats, deterministically and atomically."""

from __future__ import annotations

import hashlib
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mta_plugin.boxes import ATTRIBUTES, CATEGORY_TO_DETECTION
from mta_plugin.data import TABLE_NAMES, generate_synthetic_dataset
from mta_plugin.data.synthetic import generator as generator_module
from mta_plugin.data.synthetic import main
from mta_plugin.errors import MTAConfigError

HEX32 = re.compile(r"^[0-9a-f]{32}$")
VEHICLES = {"car", "truck", "bus", "trailer", "construction_vehicle"}


def _table(root: Path, name: str) -> list[dict]:
    return json.loads((root / "v1.0-trainval" / f"{name}.json").read_text())


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def test_deterministic_given_the_seed(tmp_path: Path) -> None:
    kwargs = {"num_scenes": 2, "samples_per_scene": 2, "image_size": (32, 18)}
    a = generate_synthetic_dataset(tmp_path / "a", seed=3, **kwargs)
    b = generate_synthetic_dataset(tmp_path / "b", seed=3, **kwargs)
    c = generate_synthetic_dataset(tmp_path / "c", seed=4, **kwargs)
    assert _digest(a.root) == _digest(b.root)
    assert _digest(a.root) != _digest(c.root)


def test_tables_tokens_and_links(tiny_dataset) -> None:
    root = tiny_dataset.root
    for name in TABLE_NAMES:
        assert (root / "v1.0-trainval" / f"{name}.json").is_file()
    for name in (
        "scene",
        "sample",
        "sample_data",
        "sample_annotation",
        "instance",
        "category",
        "attribute",
        "sensor",
        "calibrated_sensor",
        "ego_pose",
        "log",
    ):
        assert all(HEX32.match(r["token"]) for r in _table(root, name)), name
    assert {r["token"] for r in _table(root, "visibility")} == {"1", "2", "3", "4"}
    samples = {s["token"]: s for s in _table(root, "sample")}
    for scene in _table(root, "scene"):
        chain, token = [], scene["first_sample_token"]
        while token:
            chain.append(token)
            token = samples[token]["next"]
        assert len(chain) == scene["nbr_samples"] == 3 and chain[-1] == scene["last_sample_token"]
        stamps = [samples[t]["timestamp"] for t in chain]
        assert np.all(np.diff(stamps) == 500_000)
    sd = _table(root, "sample_data")
    assert len(sd) == 7 * len(samples) and all(r["is_key_frame"] for r in sd)
    for record in sd:
        if record["fileformat"] == "pcd":  # LIDAR_TOP: a record, no point cloud file
            assert record["filename"].startswith("samples/LIDAR_TOP/")
            assert not (root / record["filename"]).exists()
        else:
            with Image.open(root / record["filename"]) as image:
                assert image.size == (record["width"], record["height"]) == (64, 36)
    anns = {a["token"]: a for a in _table(root, "sample_annotation")}
    for ann in anns.values():
        assert ann["prev"] == "" or anns[ann["prev"]]["next"] == ann["token"]
        assert len(ann["size"]) == 3 and len(ann["rotation"]) == 4
    for inst in _table(root, "instance"):
        assert anns[inst["first_annotation_token"]]["prev"] == ""
        assert anns[inst["last_annotation_token"]]["next"] == ""


def test_intrinsics_scaled_to_the_image_size(tiny_dataset) -> None:
    cams = [c for c in _table(tiny_dataset.root, "calibrated_sensor") if c["camera_intrinsic"]]
    assert len(cams) == 6 * 4
    for cam in cams:
        k = np.array(cam["camera_intrinsic"])
        # nuScenes focal lengths ~1266 px (~809 px for CAM_BACK) at 1600 px width.
        assert k[0, 0] * 1600 / 64 == pytest.approx(1266, abs=10) or k[
            0, 0
        ] * 1600 / 64 == pytest.approx(809, abs=5)
        assert 0 < k[0, 2] < 64 and 0 < k[1, 2] < 36 and k[2].tolist() == [0, 0, 1]


def test_moving_objects_move_and_attributes_match(tiny_dataset) -> None:
    anns = {a["token"]: a for a in _table(tiny_dataset.root, "sample_annotation")}
    samples = {s["token"]: s for s in _table(tiny_dataset.root, "sample")}
    attr_names = {a["token"]: a["name"] for a in _table(tiny_dataset.root, "attribute")}
    moving_seen = 0
    for token, truth in tiny_dataset.annotations.items():
        ann = anns[token]
        attr = attr_names[ann["attribute_tokens"][0]] if ann["attribute_tokens"] else None
        assert attr == truth.attribute and (attr is None or attr in ATTRIBUTES)
        speed = math.hypot(truth.box[7], truth.box[8])
        if ann["next"]:
            nxt = anns[ann["next"]]
            dt = (
                samples[nxt["sample_token"]]["timestamp"]
                - samples[ann["sample_token"]]["timestamp"]
            ) * 1e-6
            moved = math.dist(ann["translation"][:2], nxt["translation"][:2])
            assert moved == pytest.approx(speed * dt, abs=1e-6)
            moving_seen += moved > 0.1
        cls = truth.detection
        if cls in VEHICLES:
            assert (attr == "vehicle.moving") == (speed > 0)
        elif cls == "pedestrian":
            assert (attr == "pedestrian.moving") == (speed > 0)
        elif cls in ("motorcycle", "bicycle"):
            assert attr in ("cycle.with_rider", "cycle.without_rider")
            assert speed == 0 or attr == "cycle.with_rider"
        elif cls in ("barrier", "traffic_cone"):
            assert attr is None and speed == 0
    assert moving_seen > 0


def test_categories_and_conditions(tiny_dataset) -> None:
    names = {c["name"] for c in _table(tiny_dataset.root, "category")}
    assert len(names) == 23 and set(CATEGORY_TO_DETECTION) <= names
    conditions = tiny_dataset.scene_conditions
    assert sum(w == "rainy" for w, _ in conditions.values()) == 2  # rain_fraction 0.5 of 4
    assert sum(t == "night" for _, t in conditions.values()) == 1
    for scene in _table(tiny_dataset.root, "scene"):
        weather, tod = conditions[scene["name"]]
        assert ("rain" in scene["description"].lower()) == (weather == "rainy")
        assert ("night" in scene["description"].lower()) == (tod == "night")
    splits = json.loads((tiny_dataset.root / "splits.json").read_text())
    assert sorted(splits["train"] + splits["val"]) == sorted(conditions)
    assert splits["val"] and not set(splits["train"]) & set(splits["val"])


def test_night_images_are_darker(tiny_dataset) -> None:
    root = tiny_dataset.root
    scene_of = {s["token"]: s["scene_token"] for s in _table(root, "sample")}
    names = {s["token"]: s["name"] for s in _table(root, "scene")}
    brightness: dict[str, list[float]] = {"night": [], "day": []}
    for record in _table(root, "sample_data"):
        if record["fileformat"] == "pcd":
            continue
        tod = tiny_dataset.scene_conditions[names[scene_of[record["sample_token"]]]][1]
        brightness[tod].append(float(np.asarray(Image.open(root / record["filename"])).mean()))
    assert max(brightness["night"]) < 0.6 * min(brightness["day"])


def test_captions_describe_distance_and_direction(tiny_dataset) -> None:
    for truth in tiny_dataset.annotations.values():
        if truth.captions is None or "final_caption" not in truth.captions:
            continue
        x, y = truth.box[0], truth.box[1]
        text = truth.captions["final_caption"]
        assert f"about {max(1, round(math.hypot(x, y)))} meters away" in text
        if x > 0 and abs(y) < 0.4 * x:
            assert "in front of the ego car" in text
        if x < 0 and abs(y) < 0.4 * -x:
            assert "behind the ego car" in text
        assert truth.captions["depth_caption"].startswith("It is about")


def test_failed_run_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    original = generator_module._DatasetWriter._save_image

    def failing(self, pixels, path):
        calls["n"] += 1
        if calls["n"] > 10:
            raise RuntimeError("disk full")
        original(self, pixels, path)

    monkeypatch.setattr(generator_module._DatasetWriter, "_save_image", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        generate_synthetic_dataset(
            tmp_path / "ds", num_scenes=2, samples_per_scene=2, image_size=(32, 18)
        )
    assert list(tmp_path.iterdir()) == []


def test_existing_root(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    root.mkdir()  # an empty folder is fine
    generate_synthetic_dataset(root, num_scenes=1, samples_per_scene=1, image_size=(32, 18))
    with pytest.raises(MTAConfigError, match="overwrite=True"):
        generate_synthetic_dataset(root, num_scenes=1, samples_per_scene=1, image_size=(32, 18))
    info = generate_synthetic_dataset(
        root, num_scenes=2, samples_per_scene=1, image_size=(32, 18), overwrite=True
    )
    assert len(_table(root, "scene")) == 2 and info.num_samples == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_scenes": 0}, "`num_scenes` to be a positive integer"),
        ({"samples_per_scene": 1.5}, "`samples_per_scene`"),
        ({"image_size": (8, 8)}, "`image_size`"),
        ({"image_format": "bmp"}, "`image_format`"),
        ({"rain_fraction": 1.5}, "`rain_fraction`"),
        ({"objects_per_scene": (5, 2)}, "`objects_per_scene`"),
        ({"seed": -1}, "`seed`"),
    ],
)
def test_bad_arguments_write_nothing(tmp_path: Path, kwargs: dict, match: str) -> None:
    with pytest.raises(MTAConfigError, match=match):
        generate_synthetic_dataset(tmp_path / "ds", **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(
            [
                str(tmp_path / "cli"),
                "--num-scenes",
                "2",
                "--samples-per-scene",
                "1",
                "--image-size",
                "32",
                "18",
                "--image-format",
                "png",
            ]
        )
        == 0
    )
    assert "wrote 2 scenes, 2 samples, 12 images" in capsys.readouterr().out
    assert list((tmp_path / "cli/samples/CAM_FRONT").glob("*.png"))


def test_demo_size_generates_well_under_a_minute(tmp_path: Path) -> None:
    start = time.perf_counter()
    info = generate_synthetic_dataset(
        tmp_path / "demo", num_scenes=40, samples_per_scene=4, image_size=(160, 90)
    )
    elapsed = time.perf_counter() - start
    assert info.num_images == 40 * 4 * 6
    assert elapsed < 30.0, f"demo generation took {elapsed:.1f}s"
