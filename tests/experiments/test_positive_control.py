"""``experiment=positive_control`` (one arm) and ``-m experiment=positive_control_compare`` (the sweep) at tiny size,
end to end: every arm composes, trains and writes the readouts; mta-compare reads the sweep with the committed
success criteria (docs/positive_control_criteria.yaml), whose arms and metrics must all exist in the sweep."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

ROOT = Path(__file__).resolve().parents[2]
CRITERIA = ROOT / "docs" / "positive_control_criteria.yaml"
ARMS = ("baseline", "mta", "bla", "dca", "dca_balanced", "bla_permuted", "bla_no_colour", "bla_ideal", "oracle")
TINY = ["data.generate_if_missing.num_scenes=5", "data.generate_if_missing.samples_per_scene=2",
        "data.image_size=[96,54]", "trainer.max_epochs=1", "trainer.limit_train_batches=3",
        "evaluate.bev_samples=0", "export.enabled=false", "mta.text_encoder.kind=hashing",
        "+mta.text_encoder.dim=32", "stages.caption_lm.steps=20", "stages.caption_lm.batch_size=8",
        "stages.detector.epochs=1", "trainer.enable_progress_bar=false"]


def _compose(*overrides: str):
    with initialize_config_module("mta_plugin.conf", version_base="1.3"):
        return compose("train", overrides=list(overrides))


def test_arms_differ_only_in_what_they_say():
    base = _compose("experiment=positive_control", "arm=baseline")
    assert base.data.generate_if_missing.paint is True and base.model.stack.object_token == "box+lift+image"
    assert base.model.metrics.colour and base.model.metrics.matched_captions
    expected = {
        "mta": {"mta.enabled": True, "mta.bla.enabled": True, "mta.dca.enabled": True},
        "bla": {"mta.enabled": True, "mta.dca.enabled": False},
        "dca": {"mta.bla.enabled": False, "mta.dca.weight": 0.01},
        "bla_permuted": {"mta.dca.enabled": False, "mta.bla.control": "permuted_targets"},
        "bla_no_colour": {"mta.dca.enabled": False, "model.bla_targets": "without_colour"},
        "bla_ideal": {"mta.dca.enabled": False, "model.bla_targets": "colour"},
        "bla_colour_caption": {"mta.dca.enabled": False, "model.bla_targets": "colour_and_caption"},
        "oracle": {"mta.enabled": False, "model.stack.oracle_colour": True},
    }
    from omegaconf import OmegaConf

    for arm, values in expected.items():
        cfg = _compose("experiment=positive_control", f"arm={arm}")
        for key, value in values.items():
            assert OmegaConf.select(cfg, key) == value, (arm, key)
        # nothing but the MTA loss, the BLA target text and the oracle differs from the baseline
        plain, bare = OmegaConf.to_container(cfg), OmegaConf.to_container(base)  # interpolations unresolved
        for section in ("data", "trainer", "optimizer", "loss_weights", "stages", "seed", "evaluate"):
            assert plain[section] == bare[section], (arm, section)


def test_bla_targets_say_what_each_arm_claims():
    from types import SimpleNamespace

    from mta_plugin.errors import MTAConfigError
    from mta_plugin.reference.lit import ReferenceLitModule, bla_target_texts

    captions = ["A red parked car about 12 meters away in front, not moving.", "The object is ignored"]
    assert bla_target_texts(captions) == captions
    assert bla_target_texts(captions, "without_colour") == ["A parked car about 12 meters away in front, not moving.",
                                                            captions[1]]
    assert bla_target_texts(captions, "colour") == ["red", captions[1]]
    assert bla_target_texts(captions, "colour_and_caption") == [f"red. {captions[0]}", captions[1]]
    # the module embeds what its bla_targets names
    module = SimpleNamespace(bla_targets="colour_and_caption")
    assert ReferenceLitModule.bla_texts(module, captions) == [f"red. {captions[0]}", captions[1]]
    with pytest.raises(MTAConfigError, match="bla_targets"):
        bla_target_texts(captions, "colour+caption")
    with pytest.raises(MTAConfigError, match="bla_targets"):
        ReferenceLitModule(stack={}, bla_targets="colour+caption")


@pytest.mark.slow
def test_one_arm_and_the_sweep_run_at_tiny_size_and_the_criteria_fit_the_sweep(tmp_path):
    shared = [f"data.data_root={tmp_path / 'data'}", f"mta.text_cache_dir={tmp_path / 'cache'}",
              f"stages.cache_dir={tmp_path / 'stages'}"]
    one = subprocess.run([sys.executable, "-m", "mta_plugin.cli.train", "experiment=positive_control", *TINY,
                          *shared, f"paths.output_dir={tmp_path / 'one'}"], capture_output=True, text=True,
                         timeout=900, cwd=tmp_path)
    assert one.returncode == 0, one.stderr[-3000:]
    metrics = json.loads((tmp_path / "one" / "results.json").read_text())["metrics"]
    assert {"colour/accuracy", "colour/forced_accuracy", "colour/nll", "colour/probe_accuracy",
            "agreement/caption_follows_detector"} <= set(metrics)
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "mta_plugin.cli.train", "-m", "experiment=positive_control_compare", "seed=0,1",
           *TINY, *shared, f"hydra.sweep.dir={sweep}"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert sorted(p.name for p in sweep.iterdir() if p.is_dir()) == sorted(
        f"arm={arm},seed={seed}" for arm in ARMS for seed in (0, 1))
    done = subprocess.run([sys.executable, "-m", "mta_plugin.cli.compare", str(sweep), "--baseline", "arm=baseline",
                           "--criteria", str(CRITERIA)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "criteria:" in done.stdout
    table = list(csv.DictReader((sweep / "summary.csv").open()))
    assert {r["arm"] for r in table} == {f"arm={arm}" for arm in ARMS}
    # the manipulation checks: MTA's heads read on the val split, in the runs that have them, and only there
    def checks(arm: str) -> set[str]:
        metrics = json.loads((sweep / f"arm={arm},seed=0" / "results.json").read_text())["metrics"]
        return {k for k in metrics if k.startswith("mta/")}

    assert checks("mta") == {"mta/bla", "mta/bla_cosine", "mta/dca", "mta/dca_top1", "mta/dca_top1_chance",
                             "mta/dca_attention_entropy"}
    assert checks("bla") == checks("bla_permuted") == {"mta/bla", "mta/bla_cosine"}
    assert checks("baseline") == checks("oracle") == set()
