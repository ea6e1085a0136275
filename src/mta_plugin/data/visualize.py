"""Bird's-eye-view pictures of ground-truth and predicted boxes (matplotlib, Agg, no pyplot).

The ego frame is drawn from above with the ego car's heading (+x) pointing up and its left
(+y) pointing left, as in nuScenes' BEV renderings. What a reader needs is on the picture:

* ground truth solid and filled, predictions dashed, both said in the legend;
* the predictions drawn are the top ``k`` by score (optionally above a score threshold), and
  the legend says ``k``, the threshold and how many of how many are drawn;
* captioned objects carry a tag (``GT1``, ``P1``, ...) joined to their box by a leader line;
  tags are placed so that no two overlap (nor the legend or the ego car), and the caption
  list under the plot says which are ground truth and which predictions;
* ``radius`` crops the view to a disc around the ego car and counts what lies outside.
"""

from __future__ import annotations

import math
import os
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mta_plugin._fileio import atomic_open
from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.data.geometry import box_corners
from mta_plugin.errors import MTAConfigError, MTAError, ShapeError

_PALETTE = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
CLASS_PLOT_COLOURS: dict[str, str] = dict(zip(DETECTION_CLASSES, _PALETTE, strict=True))
"""Matplotlib colour per detection class (tab10) for BEV plots."""
LABEL_GID = "bev-label"
"""``gid`` of the tag annotations (``GT1``, ``P1``, ...), to find them in a drawn Axes."""
_TAG_FONTSIZE = 8
_TAG_PAD = 0.2  # of the font size, around the tag text
_GAP_PX = 2.0  # free pixels kept between two tags
_RADII_PT = (16, 24, 34, 46, 60, 76, 95, 118, 145, 175)
_ANGLES_DEG = (45, 135, -45, -135, 90, -90, 0, 180, 22.5, 67.5, 112.5, 157.5, -22.5, -67.5, -112.5, -157.5)


@dataclass(frozen=True)
class _Tag:
    """One captioned object: its tag, anchor (plot coordinates), colour and caption line."""

    text: str
    anchor: tuple[float, float]
    colour: str
    line: str


def _as_array(value: Any, name: str, width: int | None) -> np.ndarray:
    if value is None:
        return np.zeros((0, width or 0)) if width else np.zeros((0,), dtype=np.int64)
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    array = np.asarray(value)
    if width is not None:
        array = array.reshape(-1, array.shape[-1]) if array.size else np.zeros((0, width))
        if array.shape[1] < 7:
            raise ShapeError(
                f"Expected `{name}` to be [n, >=7] decoded boxes (x, y, z, w, l, h, yaw, ...), "
                f"got shape {tuple(np.shape(value))}"
            )
    return array


def _draw_boxes(ax: Any, boxes: np.ndarray, labels: np.ndarray, predicted: bool, clip: Any) -> None:
    from matplotlib.patches import Polygon

    corners = box_corners(boxes[:, :7])[:, :4, :2] if len(boxes) else np.zeros((0, 4, 2))
    style = {"linestyle": "--" if predicted else "-", "linewidth": 1.0 if predicted else 1.4}
    for i, quad in enumerate(corners):
        colour = _colour(int(labels[i]))
        xy = np.stack([-quad[:, 1], quad[:, 0]], axis=1)  # plot x = right (-y), plot y = forward
        artists = [Polygon(xy, closed=True, facecolor="none" if predicted else colour,
                           alpha=1.0 if predicted else 0.35, edgecolor=colour, **style)]
        if not predicted:
            artists.append(Polygon(xy, closed=True, fill=False, edgecolor=colour, linewidth=1.4))
        for artist in artists:
            ax.add_patch(artist)
        front, centre = quad[:2].mean(axis=0), quad.mean(axis=0)
        (heading,) = ax.plot([-centre[1], -front[1]], [centre[0], front[0]], color=colour, **style)
        if clip is not None:
            for artist in (*artists, heading):
                artist.set_clip_path(clip)


def _colour(label: int) -> str:
    return CLASS_PLOT_COLOURS[DETECTION_CLASSES[label]] if 0 <= label < len(DETECTION_CLASSES) else "black"


def _class_name(label: int) -> str:
    return DETECTION_CLASSES[label] if 0 <= label < len(DETECTION_CLASSES) else f"class {label}"


def _draw_ego(ax: Any) -> None:
    from matplotlib.patches import FancyArrow, Rectangle

    # Ego origin is the rear axle; a 1.9 m x 4.6 m car reaching 1 m behind it.
    ax.add_patch(Rectangle((-0.95, -1.0), 1.9, 4.6, facecolor="black", edgecolor="black"))
    ax.add_patch(
        FancyArrow(0.0, 3.6, 0.0, 2.5, width=0.4, head_width=1.4, head_length=1.2, color="black")
    )


def draw_bev(
    gt_boxes: Any,
    gt_labels: Any,
    pred_boxes: Any = None,
    pred_labels: Any = None,
    captions: Sequence[str] | None = None,
    path: str | os.PathLike[str] | None = None,
    ax: Any = None,
    *,
    extent: float = 51.2,
    pred_captions: Sequence[str] | None = None,
    pred_scores: Any = None,
    top_k: int | None = 10,
    score_threshold: float | None = None,
    radius: float | None = None,
    max_captions: int = 3,
    title: str | None = None,
    dpi: int = 110,
) -> Any:
    """Draw GT (filled, solid) and predicted (dashed) boxes from above; save a PNG to ``path``.

    Args:
        gt_boxes: ``[n, >=7]`` decoded ego-frame boxes (array or tensor).
        gt_labels: ``[n]`` indices into ``DETECTION_CLASSES``.
        pred_boxes: ``[m, >=7]`` predicted boxes, or ``None``.
        pred_labels: ``[m]`` predicted labels, or ``None``.
        captions: Captions of the GT boxes (same order). A list as long as the predicted
            boxes instead (and not as long as the GT) is taken as ``pred_captions``. The
            ``max_captions`` GT objects nearest the ego car are tagged ``GT1``, ``GT2``, ...
            and their captions listed under the plot.
        path: PNG file to write (atomically). Needed unless ``ax`` is given.
        ax: A matplotlib Axes to draw into (its figure is saved when ``path`` is given too).
        extent: Half-width of the square view, metres (``radius`` replaces it when given).
        pred_captions: Captions of the predicted boxes; the ``max_captions`` best-scored drawn
            predictions (nearest without scores) are tagged ``P1``, ``P2``, ...
        pred_scores: ``[m]`` scores of the predictions. With scores, only the ``top_k``
            best (at or above ``score_threshold`` when given) are drawn; without, all are.
        top_k: How many predictions to draw at most (``None``: all that pass the threshold).
        score_threshold: Lowest score drawn, or ``None`` for no threshold.
        radius: Crop to a disc of this radius (metres) around the ego car; objects outside
            are not drawn and are counted in the legend.
        max_captions: How many captions to show per kind (GT, predicted).
        title: Axes title.
        dpi: Resolution of the saved PNG.

    Returns:
        The Axes drawn on. The tags are its annotations with ``gid`` :data:`LABEL_GID`.

    Raises:
        ShapeError: If boxes, labels, scores and captions do not match.
        MTAConfigError: If ``top_k``, ``score_threshold`` or ``radius`` is invalid.
        MTAError: If neither ``path`` nor ``ax`` is given.

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "bev.png")
        >>> gt = np.array([[10.0, 2.0, 0.8, 1.9, 4.5, 1.6, 0.3, 0.0, 0.0]])
        >>> ax = draw_bev(gt, [0], gt + 0.5, [0], ["A parked car."], path=p, pred_scores=[0.8])
        >>> os.path.getsize(p) > 0, [t.get_text() for t in ax.texts if t.get_gid() == LABEL_GID]
        (True, ['GT1'])
    """
    gt = _as_array(gt_boxes, "gt_boxes", 9)
    gl = _as_array(gt_labels, "gt_labels", None).reshape(-1)
    pb = _as_array(pred_boxes, "pred_boxes", 9)
    pl = _as_array(pred_labels, "pred_labels", None).reshape(-1)
    for boxes, labels, name in ((gt, gl, "gt"), (pb, pl, "pred")):
        if len(boxes) != len(labels):
            raise ShapeError(
                f"Expected `{name}_labels` to have one label per box ({len(boxes)}), "
                f"got {len(labels)}"
            )
    scores = _scores(pred_scores, len(pb))
    _check_view(top_k, score_threshold, radius)
    gt_captions, pred_captions = _match_captions(captions, pred_captions, len(gt), len(pb))
    if ax is None and path is None:
        raise MTAError("Expected `path` or `ax` to be given, got neither")
    chosen, pred_text = _select_predictions(scores, len(pb), top_k, score_threshold)
    view = Selection(gt, gl, gt_captions, pb[chosen], pl[chosen],
                     None if pred_captions is None else [pred_captions[i] for i in chosen],
                     None if scores is None else scores[chosen]).crop(radius)
    own_figure = ax is None
    if ax is None:
        from matplotlib.figure import Figure

        ax = Figure(figsize=(6.0, 6.2)).add_axes((0.12, 0.1, 0.84, 0.85))
    clip = _crop_patch(ax, radius)
    _draw_boxes(ax, view.gt, view.gt_labels, predicted=False, clip=clip)
    _draw_boxes(ax, view.pred, view.pred_labels, predicted=True, clip=clip)
    _draw_ego(ax)
    tags = _tags(view.gt, view.gt_labels, view.gt_captions, None, max_captions, "GT", "ground truth")
    tags += _tags(view.pred, view.pred_labels, view.pred_captions, view.pred_scores, max_captions, "P",
                  "prediction")
    if tags:
        _caption_block(ax, [t.line for t in tags], own_figure)
    crop_text = None if radius is None else view.crop_text(radius)
    _decorate(ax, np.concatenate([view.gt_labels, view.pred_labels]).astype(np.int64),
              radius if radius is not None else extent, title, pred_text, crop_text)
    if path is not None:
        ax.figure.set_dpi(dpi)  # place the tags at the resolution they are saved at
    hidden = _place_tags(ax, tags)
    if hidden:
        ax.figure.text(0.99, 0.005, f"{hidden} tag(s) not drawn: no free place", fontsize=7, ha="right",
                       va="bottom", color="dimgray")
    if path is not None:
        with atomic_open(Path(path), "wb") as handle:
            ax.figure.savefig(handle, format="png", dpi=dpi)
    return ax


def _scores(pred_scores: Any, count: int) -> np.ndarray | None:
    if pred_scores is None:
        return None
    scores = _as_array(pred_scores, "pred_scores", None).reshape(-1).astype(np.float64)
    if len(scores) != count:
        raise ShapeError(f"Expected `pred_scores` to have one score per predicted box ({count}), got {len(scores)}")
    if np.isnan(scores).any():
        raise ShapeError("Expected `pred_scores` without NaN, got NaN")
    return scores


def _check_view(top_k: Any, score_threshold: Any, radius: Any) -> None:
    if top_k is not None and (not isinstance(top_k, int) or isinstance(top_k, bool) or top_k < 1):
        raise MTAConfigError(f"Expected `top_k` to be a positive integer or None, got {top_k!r}")
    if score_threshold is not None and not (isinstance(score_threshold, (int, float))
                                            and math.isfinite(score_threshold)):
        raise MTAConfigError(f"Expected `score_threshold` to be a finite number or None, got {score_threshold!r}")
    if radius is not None and not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise MTAConfigError(f"Expected `radius` to be a positive number of metres or None, got {radius!r}")


def _select_predictions(
    scores: np.ndarray | None, count: int, top_k: int | None, threshold: float | None
) -> tuple[np.ndarray, str]:
    """Indices of the predictions to draw (best first) and the legend text saying which."""
    if scores is None:
        return np.arange(count), f"prediction (dashed): all {count}, no scores given"
    candidates = np.flatnonzero(scores >= threshold) if threshold is not None else np.arange(count)
    order = candidates[np.argsort(-scores[candidates], kind="stable")]
    chosen = order if top_k is None else order[:top_k]
    rule = "all" if top_k is None else f"top {top_k} by score"
    if threshold is not None:
        rule += f", score ≥ {threshold:g}"
    return chosen, f"prediction (dashed): {rule}; {len(chosen)} of {count} drawn"


@dataclass(frozen=True)
class Selection:
    """The boxes, labels, captions and scores that a picture shows (GT and predictions)."""

    gt: np.ndarray
    gt_labels: np.ndarray
    gt_captions: Sequence[str] | None
    pred: np.ndarray
    pred_labels: np.ndarray
    pred_captions: Sequence[str] | None
    pred_scores: np.ndarray | None
    outside: tuple[int, int] = (0, 0)

    def crop(self, radius: float | None) -> Selection:
        """The objects whose centre lies within ``radius`` of the ego car (all when ``None``)."""
        if radius is None:
            return self
        keep_gt = np.hypot(self.gt[:, 0], self.gt[:, 1]) <= radius
        keep_pred = np.hypot(self.pred[:, 0], self.pred[:, 1]) <= radius

        def pick(values: Any, keep: np.ndarray) -> Any:
            if values is None:
                return None
            return values[keep] if isinstance(values, np.ndarray) else [v for v, k in zip(values, keep) if k]

        return Selection(self.gt[keep_gt], self.gt_labels[keep_gt], pick(self.gt_captions, keep_gt),
                         self.pred[keep_pred], self.pred_labels[keep_pred], pick(self.pred_captions, keep_pred),
                         pick(self.pred_scores, keep_pred),
                         (int((~keep_gt).sum()), int((~keep_pred).sum())))

    def crop_text(self, radius: float) -> str:
        """Legend title of a cropped picture: the radius and what it left out."""
        return f"within {radius:g} m; outside: {self.outside[0]} GT, {self.outside[1]} pred."


def _crop_patch(ax: Any, radius: float | None) -> Any:
    """A dotted circle of ``radius`` metres, also used to clip the boxes; ``None`` if no crop."""
    if radius is None:
        return None
    from matplotlib.patches import Circle

    circle = Circle((0.0, 0.0), radius, fill=False, edgecolor="dimgray", linestyle=":", linewidth=0.8)
    ax.add_patch(circle)
    return circle


def _match_captions(
    captions: Sequence[str] | None, pred_captions: Sequence[str] | None, n_gt: int, n_pred: int
) -> tuple[Sequence[str] | None, Sequence[str] | None]:
    """Which boxes the captions belong to: GT by default, predictions if only that fits."""
    if captions is not None and len(captions) != n_gt:
        if pred_captions is None and len(captions) == n_pred:
            return None, captions
        raise ShapeError(
            f"Expected `captions` to have one caption per GT box ({n_gt}) or per predicted box "
            f"({n_pred}), got {len(captions)}"
        )
    if pred_captions is not None and len(pred_captions) != n_pred:
        raise ShapeError(
            f"Expected `pred_captions` to have one caption per predicted box ({n_pred}), "
            f"got {len(pred_captions)}"
        )
    return captions, pred_captions


def _tags(
    boxes: np.ndarray,
    labels: np.ndarray,
    captions: Sequence[str] | None,
    scores: np.ndarray | None,
    limit: int,
    prefix: str,
    kind: str,
) -> list[_Tag]:
    """Tag the ``limit`` best-scored (else nearest) captioned boxes; lines say GT or prediction."""
    if not captions or limit <= 0 or not len(boxes):
        return []
    if scores is not None:
        order = np.argsort(-scores, kind="stable")[:limit]
    else:
        order = np.argsort(np.hypot(boxes[:, 0], boxes[:, 1]), kind="stable")[:limit]
    tags = []
    for number, i in enumerate(order, start=1):
        details = [kind, _class_name(int(labels[i]))]
        if scores is not None:
            details.append(f"score {scores[i]:.2f}")
        text = f"{prefix}{number}"
        line = textwrap.fill(f"{text} [{', '.join(details)}]: {captions[i]}", width=80)
        tags.append(_Tag(text, (float(-boxes[i, 1]), float(boxes[i, 0])), _colour(int(labels[i])), line))
    return tags


def _renderer(figure: Any) -> Any:
    """The figure's renderer, attaching an Agg canvas to a canvas-less figure (what savefig does)."""
    if not hasattr(figure.canvas, "get_renderer"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        FigureCanvasAgg(figure)
    return figure.canvas.get_renderer()


def _place_tags(ax: Any, tags: Sequence[_Tag]) -> int:
    """Draw each tag at the first free spot around its anchor, with a leader line.

    Spots are tried on rings of growing radius (:data:`_RADII_PT`), in several directions; a
    spot is free when its box (tag text plus padding plus :data:`_GAP_PX`) lies inside the
    axes and overlaps no placed tag, the legend or the ego car. Returns how many tags found
    no free spot (they are left out and counted on the figure).
    """
    from matplotlib.transforms import Bbox

    renderer = _renderer(ax.figure)
    ax.figure.draw_without_rendering()  # final legend layout (its extent moves at the first draw)
    points = ax.figure.dpi / 72.0
    frame = ax.get_window_extent(renderer)
    taken = [ax.transData.transform_bbox(Bbox.from_extents(-1.0, -1.5, 1.0, 6.5))]  # ego car and arrow
    legend = ax.get_legend()
    if legend is not None:
        taken.append(legend.get_window_extent(renderer))
    hidden = 0
    for tag in tags:
        probe = ax.text(0.0, 0.0, tag.text, fontsize=_TAG_FONTSIZE, weight="bold")
        size = probe.get_window_extent(renderer)
        probe.remove()
        half_w = size.width / 2 + _TAG_PAD * _TAG_FONTSIZE * points + _GAP_PX
        half_h = size.height / 2 + _TAG_PAD * _TAG_FONTSIZE * points + _GAP_PX
        ax_x, ax_y = ax.transData.transform(tag.anchor)
        outward = math.degrees(math.atan2(*tag.anchor[::-1])) if any(tag.anchor) else 45.0
        spot = _free_spot(ax_x, ax_y, half_w, half_h, points, frame, taken, outward)
        if spot is None:
            hidden += 1
            continue
        taken.append(spot[1])
        dashed = not tag.text.startswith("GT")
        ax.annotate(
            tag.text, tag.anchor, xytext=(spot[0][0] / points, spot[0][1] / points), textcoords="offset points",
            ha="center", va="center", fontsize=_TAG_FONTSIZE, weight="bold", gid=LABEL_GID, annotation_clip=False,
            bbox={"boxstyle": f"square,pad={_TAG_PAD}", "facecolor": "white", "edgecolor": tag.colour,
                  "linewidth": 0.8, "alpha": 0.9, "linestyle": "--" if dashed else "-"},
            arrowprops={"arrowstyle": "-", "color": tag.colour, "linewidth": 0.9, "shrinkA": 0, "shrinkB": 0,
                        "linestyle": "--" if dashed else "-"},
        )
    return hidden


def _free_spot(x: float, y: float, half_w: float, half_h: float, points: float, frame: Any,
               taken: list[Any], outward: float) -> tuple[tuple[float, float], Any] | None:
    """``((dx, dy) in pixels, reserved box)`` of the first free spot around ``(x, y)``, or None.

    Directions are tried nearest first to ``outward`` (away from the ego car, where the
    picture is less crowded).
    """
    from matplotlib.transforms import Bbox

    angles = sorted(_ANGLES_DEG, key=lambda a: abs((a - outward + 180.0) % 360.0 - 180.0))
    for radius in _RADII_PT:
        for angle in angles:
            dx = radius * points * math.cos(math.radians(angle))
            dy = radius * points * math.sin(math.radians(angle))
            box = Bbox.from_extents(x + dx - half_w, y + dy - half_h, x + dx + half_w, y + dy + half_h)
            inside = frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1
            if inside and not any(box.overlaps(other) for other in taken):
                return (dx, dy), box
    return None


def _caption_block(ax: Any, lines: list[str], own_figure: bool) -> None:
    """Write caption lines under the plot; grow our own figure so they never overlap it."""
    text = "\n".join(lines)
    bottom = 0.015
    if own_figure:
        text_height = 0.135 * (text.count("\n") + 1) + 0.1  # inches at fontsize 8 (1.2 line spacing)
        height = 6.2 + text_height
        ax.figure.set_size_inches(6.0, height)
        ax.set_position((0.12, (text_height + 0.55) / height, 0.84, 5.35 / height))
        bottom = 0.08 / height
    ax.figure.text(0.04, bottom, text, fontsize=8, va="bottom", ha="left")


def _decorate(ax: Any, labels: np.ndarray, extent: float, title: str | None, pred_text: str,
              crop_text: str | None) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("right of ego, -y [m]")
    ax.set_ylabel("ahead of ego, x [m]")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    present = sorted({int(v) for v in labels if 0 <= v < len(DETECTION_CLASSES)})
    handles = [
        Patch(color=CLASS_PLOT_COLOURS[DETECTION_CLASSES[i]], label=DETECTION_CLASSES[i])
        for i in present
    ]
    handles += [
        Line2D([], [], color="black", label="ground truth (solid)"),
        Line2D([], [], color="black", linestyle="--", label=textwrap.fill(pred_text, width=34)),
    ]
    ax.legend(handles=handles, fontsize=7, loc="upper right", framealpha=0.8, title=crop_text,
              title_fontsize=7)
    if title:
        ax.set_title(title)
