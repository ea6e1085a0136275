"""The Metric classes follow torchmetrics' convention: ``compute()`` gives 0-d tensors.

That is what ``MetricCollection`` and ``LightningModule.log_dict`` need; the functional
twins return the same 0-d float64 tensors and must hold the same values.
"""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
import torch
from torchmetrics import MetricCollection

from mta_plugin.metrics import DenseCaptioning, NuScenesDetection
from mta_plugin.metrics.functional import dense_captioning, nuscenes_detection
from tests.metrics._metrics_helpers import caption_scene, random_scene

SCORERS = ("bleu", "cider", "rouge")
_WORDS = "a red car white truck is parked moving left right of the ego lane".split()


def _data(seed: int = 0):
    rng = np.random.default_rng(seed)
    det = [random_scene(rng, 6, 12) for _ in range(4)]
    words = np.random.default_rng(seed + 1)

    def captions() -> str:
        return " ".join(words.choice(_WORDS, int(words.integers(3, 8))))

    cap = [caption_scene(rng, captions, 5, 7) for _ in range(4)]
    return [p for p, _ in det], [t for _, t in det], [p for p, _ in cap], [t for _, t in cap]


def _collection() -> MetricCollection:
    return MetricCollection({"det": NuScenesDetection(), "cap": DenseCaptioning(scorers=SCORERS)},
                            compute_groups=False)


def _assert_tensors_equal_floats(got: dict, expected: dict) -> None:
    assert set(got) == set(expected)
    for key, value in expected.items():
        assert isinstance(got[key], torch.Tensor) and got[key].ndim == 0, key
        value = float(value)
        if np.isnan(value):
            assert torch.isnan(got[key]), key
        else:
            assert float(got[key]) == pytest.approx(value, abs=1e-12), key


def test_compute_returns_0d_tensors_equal_to_the_functional_twins():
    det_p, det_t, cap_p, cap_t = _data()
    det, cap = NuScenesDetection(), DenseCaptioning(scorers=SCORERS)
    det.update(det_p, det_t)
    cap.update(cap_p, cap_t)
    expected_det = nuscenes_detection(det_p, det_t)
    expected_cap = dense_captioning(cap_p, cap_t, scorers=SCORERS)
    assert all(isinstance(v, torch.Tensor) and v.ndim == 0 and v.dtype == torch.float64
               for v in (*expected_det.values(), *expected_cap.values()))
    assert expected_cap["CIDEr@0.25"] > 0 and expected_det["mAP"] > 0  # not a vacuous comparison
    _assert_tensors_equal_floats(det.compute(), expected_det)
    _assert_tensors_equal_floats(cap.compute(), expected_cap)


def test_metric_collection_takes_both_metrics():
    det_p, det_t, cap_p, cap_t = _data()
    collection = _collection()
    # one collection, two kinds of input: each metric is updated through the collection by name
    collection["det"].update(det_p[:2], det_t[:2])
    collection["det"].update(det_p[2:], det_t[2:])
    collection["cap"].update(cap_p, cap_t)
    out = collection.compute()
    # torchmetrics flattens dict results; the two metrics' keys do not collide, so no prefix
    expected = nuscenes_detection(det_p, det_t) | dense_captioning(cap_p, cap_t, scorers=SCORERS)
    _assert_tensors_equal_floats(out, expected)
    collection.reset()
    assert collection["cap"].items().candidates == []


class _LoggingModule(L.LightningModule):
    """Validation that logs ``MetricCollection.compute()`` with ``self.log_dict``, as users write it."""

    def __init__(self, data) -> None:
        super().__init__()
        self.data = data
        self.layer = torch.nn.Linear(1, 1)
        self.metrics = _collection()

    def validation_step(self, batch, batch_idx):  # noqa: D102 - the hook under test
        det_p, det_t, cap_p, cap_t = self.data
        self.metrics["det"].update(det_p[batch_idx:batch_idx + 1], det_t[batch_idx:batch_idx + 1])
        self.metrics["cap"].update(cap_p[batch_idx:batch_idx + 1], cap_t[batch_idx:batch_idx + 1])

    def on_validation_epoch_end(self) -> None:  # noqa: D102
        values = self.metrics.compute()
        self.log_dict({k: v for k, v in values.items() if not torch.isnan(v)})
        self.metrics.reset()


def test_lightning_log_dict_takes_compute_output(tmp_path):
    data = _data()
    module = _LoggingModule(data)
    trainer = L.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path)
    trainer.validate(module, dataloaders=torch.utils.data.DataLoader(torch.zeros(4, 1), batch_size=1),
                     verbose=False)
    logged = trainer.callback_metrics
    expected_cap = dense_captioning(data[2], data[3], scorers=SCORERS)
    expected_det = nuscenes_detection(data[0], data[1])
    assert float(logged["CIDEr@0.5"]) == pytest.approx(float(expected_cap["CIDEr@0.5"]), abs=1e-6)
    assert float(logged["mAP"]) == pytest.approx(float(expected_det["mAP"]), abs=1e-6)
    assert float(logged["NDS"]) == pytest.approx(float(expected_det["NDS"]), abs=1e-6)
