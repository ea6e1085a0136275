"""`mta-train -m experiment=ablation_layer` runs ℓ = 1, 4, 8 and leaves one results.json per run."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.cli.test_train_cli import TINY


@pytest.mark.slow
def test_layer_ablation_multirun(tmp_path):
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "mta_plugin.cli.train", "-m", "experiment=ablation_layer",
           f"data.data_root={tmp_path / 'data'}", f"hydra.sweep.dir={sweep}", "export.onnx=false",
           "evaluate.bev_samples=0", *TINY]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    results = sorted(sweep.glob("*/results.json"))
    assert len(results) == 3, [str(p) for p in sweep.iterdir()]
    layers = []
    for path in results:
        payload = json.loads(path.read_text())
        layers.append(next(int(o.split("=")[1]) for o in payload["overrides"] if o.startswith("mta.bla.layer=")))
        assert payload["export"]["graph_identical"] is True and "NDS" in payload["metrics"]
    assert sorted(layers) == [1, 4, 8]
