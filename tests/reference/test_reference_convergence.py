"""What makes the demo detector learn: grid reference points, BEV query content, heatmap loss,
and the geometry round trip GT box -> image -> loss target -> head decode -> metric."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mta_plugin.boxes import DETECTION_CLASSES, decode_boxes, encode_boxes
from mta_plugin.errors import MTAConfigError
from mta_plugin.reference import BEVFormerLiteHead, project_to_cameras
from mta_plugin.reference.bev_head import grid_reference_points, sample_bev
from mta_plugin.reference.decoder import inverse_sigmoid

PCR = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def _head(**kw) -> BEVFormerLiteHead:
    torch.manual_seed(0)
    args = dict(embed_dims=16, num_queries=6, num_layers=2, bev_h=8, bev_w=8, num_heads=2, ffn_dims=32)
    return BEVFormerLiteHead(**{**args, **kw})


def test_grid_reference_points_hand_computed():
    # 6 queries: 2 rows x 3 columns at cell centres
    expected = [[1 / 6, 0.25], [0.5, 0.25], [5 / 6, 0.25], [1 / 6, 0.75], [0.5, 0.75], [5 / 6, 0.75]]
    assert torch.allclose(grid_reference_points(6), torch.tensor(expected))
    assert grid_reference_points(900).shape == (900, 2)
    assert len({tuple(p) for p in grid_reference_points(900).tolist()}) == 900
    with pytest.raises(MTAConfigError):
        grid_reference_points(0)


def test_head_starts_on_the_grid_and_random_init_does_not():
    head = _head()
    refs = head.initial_reference_points()
    assert torch.allclose(refs[:, :2], grid_reference_points(6), atol=1e-5)
    assert refs[:, 2].tolist() == pytest.approx([0.75] * 6, abs=1e-5)
    random = _head(reference_init="random").initial_reference_points()
    assert not torch.allclose(random[:, :2], grid_reference_points(6), atol=0.05)
    # same parameters either way (checkpoints and tap paths do not depend on the init)
    shapes = lambda h: {k: tuple(v.shape) for k, v in h.state_dict().items()}  # noqa: E731
    assert shapes(head) == shapes(_head(reference_init="random"))
    with pytest.raises(MTAConfigError):
        _head(reference_init="anchors")


def test_sample_bev_reads_the_cell_under_the_point():
    bev = torch.arange(2 * 3 * 4, dtype=torch.float32).view(1, 2 * 3 * 4, 1)  # value = flat index
    bev = bev.view(1, 2, 3, 4).permute(0, 2, 3, 1).reshape(1, 12, 2)  # [B, H*W, C], H=3, W=4
    # cell (i=1, j=2) centre: x = 2.5 / 4, y = 1.5 / 3; flat index i * W + j = 6 (channel 0)
    out = sample_bev(bev, (3, 4), torch.tensor([[[2.5 / 4, 1.5 / 3]]]))
    assert out.tolist() == [[[6.0, 18.0]]]


def test_heatmap_targets_peak_at_the_centre_cell():
    head = _head(point_cloud_range=(-8.0, -8.0, -5.0, 8.0, 8.0, 3.0))  # 2 m cells
    boxes = torch.tensor([[3.0, -5.0, 0.5, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
                          [20.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]])  # second is outside
    target = head.heatmap_targets([boxes], [torch.tensor([3, 1])])
    assert target.shape == (1, 10, 8, 8)
    # x = 3 -> column floor(11 / 2) = 5; y = -5 -> row floor(3 / 2) = 1
    assert target[0, 3, 1, 5] == 1.0 and int(target[0, 3].eq(1).sum()) == 1
    assert target[0, 3, 1, 6].item() == pytest.approx(math.exp(-0.5))
    assert target[0, 3, 2, 6].item() == pytest.approx(math.exp(-1.0))
    assert float(target[0, 1].sum()) == 0.0 and float(target[0, [0, 2, 4]].sum()) == 0.0


def test_heatmap_loss_hand_computed_and_in_loss_det():
    head = _head(point_cloud_range=(-8.0, -8.0, -5.0, 8.0, 8.0, 3.0))
    bev_embed = torch.randn(64, 1, 16)
    boxes = torch.tensor([[3.0, -5.0, 0.5, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]])
    labels = torch.tensor([3])
    loss = head.heatmap_loss([boxes], [labels], bev_embed)
    logits = head.heatmap_branch(bev_embed.permute(1, 2, 0).reshape(1, 16, 8, 8))
    p, t = logits.sigmoid().double(), head.heatmap_targets([boxes], [labels]).double()
    pos = t == 1
    expected = (-((1 - p) ** 2 * p.log())[pos].sum() - ((1 - t) ** 4 * p**2 * (1 - p).log())[~pos].sum())
    assert loss.item() == pytest.approx(expected.item(), rel=1e-4)
    preds = head(torch.rand(1, 1, 16, 6, 10), torch.eye(3).view(1, 1, 3, 3), torch.eye(4).view(1, 1, 4, 4), (24, 40))
    losses, _ = head.loss([boxes], [labels], preds)
    assert losses["loss_det"].item() == pytest.approx(
        (2.0 * losses["loss_cls"] + 0.25 * losses["loss_bbox"] + losses["loss_heatmap"]).item(), rel=1e-6)
    off, _ = _head(loss_heatmap_weight=0.0).loss([boxes], [labels], preds)
    assert "loss_heatmap" not in off


def test_gt_box_round_trips_render_target_decode_metric(tmp_path):
    """A GT box of the synthetic data lands on its class colour in the images (through the
    batch's intrinsics and cam2ego, as the lift projects), its loss target decodes back through
    the head's reference-point parametrisation, and as a prediction it scores AP 1."""
    from mta_plugin.data import NuScenesCaptionDataModule
    from mta_plugin.data.synthetic import CLASS_COLOURS
    from mta_plugin.metrics import NuScenesDetection
    from mta_plugin.reference.lit import batch_targets

    dm = NuScenesCaptionDataModule(tmp_path / "d", image_size=(160, 90), batch_size=4,
                                   generate_if_missing={"num_scenes": 2, "samples_per_scene": 2,
                                                        "image_format": "png"})
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    hits = seen = 0
    for b, boxes in enumerate(batch["gt_boxes"]):
        grid, valid = project_to_cameras(boxes[:, :3].float(), batch["intrinsics"][b:b + 1],
                                         batch["cam2ego"][b:b + 1], (90, 160))
        for j in range(len(boxes)):
            colour = np.asarray(CLASS_COLOURS[DETECTION_CLASSES[int(batch["gt_labels"][b][j])]], float)
            for c in torch.nonzero(valid[0, :, j]).flatten().tolist():
                u = int(((grid[0, c, j, 0] + 1) / 2 * 160 - 0.5).round().clamp(0, 159))
                v = int(((grid[0, c, j, 1] + 1) / 2 * 90 - 0.5).round().clamp(0, 89))
                pixel = batch["images"][b, c, :, v, u].double().numpy() * 255
                cosine = pixel @ colour / (np.linalg.norm(pixel) * np.linalg.norm(colour) + 1e-9)
                seen, hits = seen + 1, hits + int(cosine > 0.95)
    assert seen >= 10 and hits >= 0.9 * seen  # a few centres are hidden behind nearer objects

    head = _head(point_cloud_range=PCR)
    boxes = torch.cat(batch["gt_boxes"]).float()
    codes = encode_boxes(boxes)
    # the reference point of the box centre, and the deltas a perfect head would regress
    ref = torch.stack([(codes[:, 0] + 51.2) / 102.4, (codes[:, 1] + 51.2) / 102.4,
                       (codes[:, 4] + 5.0) / 8.0], dim=-1)
    delta = codes.clone()
    delta[:, [0, 1, 4]] = 0.0
    decoded = decode_boxes(head._decode_layer(delta, ref))
    assert torch.allclose(decoded[:, :6], boxes[:, :6], atol=1e-3)
    assert torch.allclose(torch.cos(decoded[:, 6] - boxes[:, 6]), torch.ones(len(boxes)), atol=1e-5)
    assert inverse_sigmoid(ref).isfinite().all()

    metric = NuScenesDetection()
    targets = batch_targets(batch)
    preds = [{"boxes": t["boxes"], "scores": torch.linspace(1.0, 0.5, len(t["boxes"])), "labels": t["labels"]}
             for t in targets]
    metric.update(preds, targets)
    result = metric.compute()
    present = {DETECTION_CLASSES[int(lab)] for t in targets for lab in t["labels"]}
    for name in present:
        assert result[f"AP/{name}"] == pytest.approx(1.0, abs=1e-6), name
