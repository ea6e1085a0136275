"""draw_bev: boxes land where the ego-frame coordinates say, PNG written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from PIL import Image

from mta_plugin.data import draw_bev
from mta_plugin.data.visualize import CLASS_PLOT_COLOURS
from mta_plugin.errors import MTAError, ShapeError

GT = np.array(
    [
        [20.0, 10.0, 0.9, 2.0, 4.5, 1.7, 0.0, 0.0, 0.0],  # car ahead-left
        [-15.0, -20.0, 1.4, 2.8, 8.0, 2.8, 1.2, 0.0, 0.0],  # truck behind-right
    ]
)


def test_png_shows_boxes_at_their_ego_positions(tmp_path: Path) -> None:
    path = tmp_path / "bev.png"
    ax = draw_bev(
        torch.from_numpy(GT),
        torch.tensor([0, 1]),
        GT[:1] + [1, 1, 0, 0, 0, 0, 0.2, 0, 0],
        [0],
        ["A parked car.", "A parked truck."],
        path=path,
        dpi=100,
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bev.png"]  # no temp file left
    image = np.asarray(Image.open(path).convert("RGB")).astype(float)
    height = image.shape[0]
    for box, name in ((GT[0], "car"), (GT[1], "truck")):
        # Off the heading line (drawn from the centre), inside the box: half-way to the side.
        x = box[0] - np.sin(box[6]) * box[3] / 4
        y = box[1] + np.cos(box[6]) * box[3] / 4
        # Plot coordinates: right = -y, up = +x; matplotlib's pixel origin is bottom-left.
        px, py = ax.transData.transform((-y, x))
        pixel = image[int(round(height - py)), int(round(px))]
        expected = 0.35 * np.array(to_rgb(CLASS_PLOT_COLOURS[name])) * 255 + 0.65 * 255
        np.testing.assert_allclose(pixel, expected, atol=12)
    px, py = ax.transData.transform((0.0, 1.0))  # the ego car is black
    assert image[int(round(height - py)), int(round(px))].max() < 40


def test_draw_into_a_given_axes(tmp_path: Path) -> None:
    ax = Figure().add_subplot()
    assert draw_bev(GT, [0, 1], None, None, ax=ax) is ax
    assert len(ax.patches) >= 4  # 2 boxes (fill + edge) + ego car + arrow


def test_mismatched_inputs() -> None:
    ax = Figure().add_subplot()
    with pytest.raises(ShapeError, match="`gt_labels`"):
        draw_bev(GT, [0], ax=ax)
    with pytest.raises(ShapeError, match="`captions`"):
        draw_bev(GT, [0, 1], captions=["one", "two", "three"], ax=ax)
    with pytest.raises(ShapeError, match="`pred_captions`"):
        draw_bev(GT, [0, 1], GT, [0, 1], pred_captions=["one"], ax=ax)
    with pytest.raises(ShapeError, match="decoded boxes"):
        draw_bev(GT[:, :5], [0, 1], ax=ax)
    with pytest.raises(MTAError, match="`path` or `ax`"):
        draw_bev(GT, [0, 1])


def _texts(ax) -> list[str]:
    return [t.get_text() for t in ax.texts] + [t.get_text() for t in ax.figure.texts]


def test_captions_for_gt_and_predictions() -> None:
    ax = Figure().add_subplot()
    draw_bev(GT, [0, 1], GT[:1], [0], ["gt car", "gt truck"], ax=ax, pred_captions=["pred car"])
    text = "\n".join(_texts(ax))
    assert "1: gt car" in text and "2: gt truck" in text and "P1: pred car" in text
    # A caption list that only fits the predictions is drawn for the predictions.
    ax = Figure().add_subplot()
    draw_bev(GT, [0, 1], GT[:1], [0], ["pred car"], ax=ax)
    assert "P1: pred car" in "\n".join(_texts(ax))
