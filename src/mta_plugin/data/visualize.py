"""Bird's-eye-view pictures of ground-truth and predicted boxes (matplotlib, Agg, no pyplot).

The ego frame is drawn from above with the ego car's heading (+x) pointing up and its left
(+y) pointing left, as in nuScenes' BEV renderings.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mta_plugin._fileio import atomic_open
from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.data.geometry import box_corners
from mta_plugin.errors import MTAError, ShapeError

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


def _draw_boxes(ax: Any, boxes: np.ndarray, labels: np.ndarray, predicted: bool) -> None:
    from matplotlib.patches import Polygon

    corners = box_corners(boxes[:, :7])[:, :4, :2] if len(boxes) else np.zeros((0, 4, 2))
    for i, quad in enumerate(corners):
        name = DETECTION_CLASSES[int(labels[i])] if 0 <= int(labels[i]) < 10 else None
        colour = CLASS_PLOT_COLOURS.get(name or "", "black")
        xy = np.stack([-quad[:, 1], quad[:, 0]], axis=1)  # plot x = right (-y), plot y = forward
        ax.add_patch(
            Polygon(
                xy,
                closed=True,
                facecolor=colour if not predicted else "none",
                alpha=0.35 if not predicted else 1.0,
                edgecolor=colour,
                linestyle="--" if predicted else "-",
                linewidth=1.0 if predicted else 1.4,
            )
        )
        if not predicted:
            ax.add_patch(Polygon(xy, closed=True, fill=False, edgecolor=colour, linewidth=1.4))
        front = quad[:2].mean(axis=0)
        centre = quad.mean(axis=0)
        ax.plot(
            [-centre[1], -front[1]],
            [centre[0], front[0]],
            color=colour,
            linewidth=1.0,
            linestyle="--" if predicted else "-",
        )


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
            ``max_captions`` objects nearest the ego car are numbered and their captions
            written under the plot.
        path: PNG file to write (atomically). Needed unless ``ax`` is given.
        ax: A matplotlib Axes to draw into (its figure is saved when ``path`` is given too).
        extent: Half-width of the square view, metres.
        pred_captions: Captions of the predicted boxes (numbered ``P1``, ``P2``, ...).
        max_captions: How many captions to show per kind (GT, predicted).
        title: Axes title.
        dpi: Resolution of the saved PNG.

    Returns:
        The Axes drawn on.

    Raises:
        ShapeError: If boxes, labels and captions do not match.
        MTAError: If neither ``path`` nor ``ax`` is given.

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "bev.png")
        >>> gt = np.array([[10.0, 2.0, 0.8, 1.9, 4.5, 1.6, 0.3, 0.0, 0.0]])
        >>> _ = draw_bev(gt, [0], gt + 0.5, [0], ["A parked car."], path=p)
        >>> os.path.getsize(p) > 0
        True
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
    gt_captions, pred_captions = _match_captions(captions, pred_captions, len(gt), len(pb))
    if ax is None and path is None:
        raise MTAError("Expected `path` or `ax` to be given, got neither")
    own_figure = ax is None
    if ax is None:
        from matplotlib.figure import Figure

        ax = Figure(figsize=(6.0, 6.2)).add_axes((0.12, 0.1, 0.84, 0.85))
    _draw_boxes(ax, gt, gl, predicted=False)
    _draw_boxes(ax, pb, pl, predicted=True)
    _draw_ego(ax)
    lines = _annotate(ax, gt, gt_captions, max_captions, "")
    lines += _annotate(ax, pb, pred_captions, max_captions, "P")
    if lines:
        _caption_block(ax, lines, own_figure)
    _decorate(ax, np.concatenate([gl, pl]).astype(np.int64), extent, title)
    if path is not None:
        with atomic_open(Path(path), "wb") as handle:
            ax.figure.savefig(handle, format="png", dpi=dpi)
    return ax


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


def _annotate(
    ax: Any, boxes: np.ndarray, captions: Sequence[str] | None, limit: int, prefix: str
) -> list[str]:
    """Number the ``limit`` boxes nearest the ego car; return their caption lines."""
    if not captions or limit <= 0 or not len(boxes):
        return []
    order = np.argsort(np.hypot(boxes[:, 0], boxes[:, 1]), kind="stable")[:limit]
    lines = []
    for number, i in enumerate(order, start=1):
        ax.annotate(
            f"{prefix}{number}",
            (-boxes[i, 1], boxes[i, 0]),
            xytext=(4, 4),
            textcoords="offset points",
            fontsize=9,
            weight="bold",
        )
        lines.append(textwrap.fill(f"{prefix}{number}: {captions[i]}", width=80))
    return lines


def _caption_block(ax: Any, lines: list[str], own_figure: bool) -> None:
    """Write caption lines under the plot; grow our own figure so they never overlap it."""
    text = "\n".join(lines)
    bottom = 0.015
    if own_figure:
        text_height = 0.15 * (text.count("\n") + 1) + 0.1  # inches at fontsize 8
        height = 6.2 + text_height
        ax.figure.set_size_inches(6.0, height)
        ax.set_position((0.12, (text_height + 0.55) / height, 0.84, 5.35 / height))
        bottom = 0.08 / height
    ax.figure.text(0.04, bottom, text, fontsize=8, va="bottom", ha="left")


def _decorate(ax: Any, labels: np.ndarray, extent: float, title: str | None) -> None:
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
        Line2D([], [], color="black", label="ground truth"),
        Line2D([], [], color="black", linestyle="--", label="prediction"),
    ]
    ax.legend(handles=handles, fontsize=7, loc="upper right", framealpha=0.8)
    if title:
        ax.set_title(title)
