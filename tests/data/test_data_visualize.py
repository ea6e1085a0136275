"""draw_bev: boxes land where the ego-frame coordinates say, PNG written atomically; the
top-k predictions, the legend, tagged captions, non-overlapping tags, the radius crop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from PIL import Image

from mta_plugin.data import draw_bev
from mta_plugin.data.visualize import CLASS_PLOT_COLOURS, LABEL_GID
from mta_plugin.errors import MTAConfigError, MTAError, ShapeError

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
    assert "GT1 [ground truth, car]: gt car" in text and "GT2 [ground truth, truck]: gt truck" in text
    assert "P1 [prediction, car]: pred car" in text
    assert sorted(t.get_text() for t in ax.texts if t.get_gid() == LABEL_GID) == ["GT1", "GT2", "P1"]
    # A caption list that only fits the predictions is drawn for the predictions.
    ax = Figure().add_subplot()
    draw_bev(GT, [0, 1], GT[:1], [0], ["pred car"], ax=ax, pred_scores=[0.4])
    assert "P1 [prediction, car, score 0.40]: pred car" in "\n".join(_texts(ax))


def _crowd(seed: int = 0, n: int = 14, extra: int = 6):
    """Many objects within 15 m of the ego car (where tags crowd) and a few far ones."""
    rng = np.random.default_rng(seed)
    gt = np.zeros((n, 9))
    gt[:, 0] = rng.uniform(-12, 14, n)
    gt[:, 1] = rng.uniform(-10, 10, n)
    gt[:, 3:6] = [1.9, 4.4, 1.6]
    gt[:, 6] = rng.uniform(-3, 3, n)
    gt[-3:, :2] = [[40, 20], [-35, -30], [5, 45]]
    labels = rng.integers(0, 10, n)
    pred = np.concatenate([gt + np.r_[rng.normal(0, 0.6, 2), np.zeros(7)], gt[:extra] + 3.0])
    pred_labels = np.concatenate([labels, labels[:extra]])
    scores = rng.uniform(0, 1, len(pred))
    captions = [f"GT caption {i}." for i in range(n)]
    pred_captions = [f"Predicted caption {i}." for i in range(len(pred))]
    return gt, labels, pred, pred_labels, scores, captions, pred_captions


def _dashed_polygons(ax) -> list:
    return [p for p in ax.patches if type(p).__name__ == "Polygon" and p.get_linestyle() == "--"]


def test_top_k_predictions_above_the_threshold_are_drawn_and_the_legend_says_so() -> None:
    gt, labels, pred, pred_labels, scores, captions, pred_captions = _crowd()
    ax = Figure().add_subplot()
    draw_bev(gt, labels, pred, pred_labels, ax=ax, pred_scores=scores, top_k=5, score_threshold=0.3)
    expected = np.sort(scores[scores >= 0.3])[::-1][:5]
    assert len(expected) == 5 and (scores < 0.3).any()
    drawn = _dashed_polygons(ax)
    assert len(drawn) == 5
    # the drawn ones are exactly the five best: compare their centres with those boxes' centres
    best = pred[np.argsort(-scores, kind="stable")[:5]]
    centres = sorted(tuple(np.round(p.get_xy()[:4].mean(axis=0), 6)) for p in drawn)
    assert centres == sorted(tuple(np.round([-b[1], b[0]], 6)) for b in best)
    legend = ax.get_legend()
    texts = [t.get_text().replace("\n", " ") for t in legend.get_texts()]
    assert "ground truth (solid)" in texts
    assert f"prediction (dashed): top 5 by score, score ≥ 0.3; 5 of {len(pred)} drawn" in texts
    styles = {t.get_text().replace("\n", " ")[:10]: line.get_linestyle()
              for t, line in zip(legend.get_texts()[-2:], legend.get_lines()[-2:], strict=True)}
    assert styles == {"ground tru": "-", "prediction": "--"}
    ax = Figure().add_subplot()
    draw_bev(gt, labels, pred, pred_labels, ax=ax)  # no scores: all drawn, and said
    assert len(_dashed_polygons(ax)) == len(pred)
    assert f"prediction (dashed): all {len(pred)}, no scores given" in [
        t.get_text().replace("\n", " ") for t in ax.get_legend().get_texts()]


def _overlap_area(a, b) -> float:
    width = min(a.x1, b.x1) - max(a.x0, b.x0)
    height = min(a.y1, b.y1) - max(a.y0, b.y0)
    return max(width, 0.0) * max(height, 0.0)


@pytest.mark.parametrize("radius", [None, 20.0])
def test_no_two_tags_overlap_and_each_has_a_leader_line(tmp_path: Path, radius) -> None:
    gt, labels, pred, pred_labels, scores, captions, pred_captions = _crowd()
    ax = draw_bev(gt, labels, pred, pred_labels, captions, path=tmp_path / "bev.png",
                  pred_captions=pred_captions, pred_scores=scores, top_k=10, max_captions=8, radius=radius)
    figure = ax.figure
    figure.canvas.draw()  # the saved resolution: measure what the PNG shows
    renderer = figure.canvas.get_renderer()
    tags = [t for t in ax.texts if t.get_gid() == LABEL_GID]
    assert len(tags) == 16 and not [t for t in figure.texts if "not drawn" in t.get_text()]
    boxes = [t.get_bbox_patch().get_window_extent(renderer) for t in tags]
    legend = ax.get_legend().get_window_extent(renderer)
    frame = ax.get_window_extent(renderer)
    for i, a in enumerate(boxes):
        assert _overlap_area(a, legend) == 0.0, tags[i].get_text()
        assert frame.x0 <= a.x0 and a.x1 <= frame.x1 and frame.y0 <= a.y0 and a.y1 <= frame.y1
        for j in range(i + 1, len(boxes)):
            assert _overlap_area(a, boxes[j]) == 0.0, (tags[i].get_text(), tags[j].get_text())
    # leader lines start at a box centre (plot coordinates: right = -y, up = +x)
    centres = {(round(-b[1], 6), round(b[0], 6)) for b in np.concatenate([gt, pred])}
    for tag in tags:
        assert tag.arrow_patch is not None
        assert (round(tag.xy[0], 6), round(tag.xy[1], 6)) in centres
    text = "\n".join(t.get_text() for t in figure.texts)
    assert text.count("[ground truth,") == 8 and text.count("[prediction,") == 8


def test_radius_crops_and_counts_what_is_outside() -> None:
    gt, labels, pred, pred_labels, scores, *_ = _crowd()
    ax = Figure().add_subplot()
    draw_bev(gt, labels, pred, pred_labels, ax=ax, pred_scores=scores, top_k=None, radius=20.0)
    outside_gt = int((np.hypot(gt[:, 0], gt[:, 1]) > 20).sum())
    outside_pred = int((np.hypot(pred[:, 0], pred[:, 1]) > 20).sum())
    assert outside_gt == 3 and outside_pred >= 3
    assert ax.get_xlim() == (-20.0, 20.0) and ax.get_ylim() == (-20.0, 20.0)
    assert len(_dashed_polygons(ax)) == len(pred) - outside_pred
    assert ax.get_legend().get_title().get_text() == f"within 20 m; outside: {outside_gt} GT, {outside_pred} pred."
    assert all(p.get_clip_path() is not None for p in _dashed_polygons(ax))


def test_bad_view_arguments_are_refused() -> None:
    ax = Figure().add_subplot()
    with pytest.raises(MTAConfigError, match="`top_k`"):
        draw_bev(GT, [0, 1], GT, [0, 1], ax=ax, pred_scores=[0.1, 0.2], top_k=0)
    with pytest.raises(MTAConfigError, match="`score_threshold`"):
        draw_bev(GT, [0, 1], GT, [0, 1], ax=ax, pred_scores=[0.1, 0.2], score_threshold=float("nan"))
    with pytest.raises(MTAConfigError, match="`radius`"):
        draw_bev(GT, [0, 1], ax=ax, radius=-5.0)
    with pytest.raises(ShapeError, match="`pred_scores`"):
        draw_bev(GT, [0, 1], GT, [0, 1], ax=ax, pred_scores=[0.1])


def test_draw_samples_draws_low_scored_predictions_with_the_rule_in_the_legend(tmp_path, monkeypatch) -> None:
    import mta_plugin.data as data
    from mta_plugin.reference.evaluation import draw_samples

    drawn = []

    def spy(*args, **kwargs):
        drawn.append(real(*args, **kwargs))
        return drawn[-1]

    real = data.draw_bev
    monkeypatch.setattr(data, "draw_bev", spy)
    boxes = torch.from_numpy(GT).float()
    sample = {"sample_token": "abcdef0123", "target": {"boxes": boxes, "labels": torch.tensor([0, 1]),
                                                       "captions": ["gt car", "gt truck"]},
              "pred": {"boxes": boxes, "labels": torch.tensor([0, 1]), "scores": torch.tensor([0.05, 0.2]),
                       "captions": ["pred car", "pred truck"]}}
    paths = draw_samples([sample], tmp_path, top_k=1)
    assert [p.name for p in paths] == ["bev_00.png"] and paths[0].is_file()
    ax = drawn[0]
    assert len(_dashed_polygons(ax)) == 1  # scores below the old hidden 0.3 are drawn
    assert "prediction (dashed): top 1 by score; 1 of 2 drawn" in [
        t.get_text().replace("\n", " ") for t in ax.get_legend().get_texts()]
    assert "P1 [prediction, truck, score 0.20]: pred truck" in "\n".join(t.get_text() for t in ax.figure.texts)
