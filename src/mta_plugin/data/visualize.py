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

from mta_plugin.boxes import DETECTION_CLASSES
from mta_plugin.data._io import atomic_open
from mta_plugin.data.geometry import box_corners
from mta_plugin.errors import ShapeError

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
        captions: Captions of the GT objects (same order); the ``max_captions`` nearest are
            numbered on the plot and written under it.
        path: PNG file to write (atomically). Needed unless ``ax`` is given.
        ax: A matplotlib Axes to draw into (its figure is saved when ``path`` is given too).
        extent: Half-width of the square view, metres.
        max_captions: How many captions to show.
        title: Axes title.
        dpi: Resolution of the saved PNG.

    Returns:
        The Axes drawn on.

    Raises:
        ShapeError: If boxes and labels do not match.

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
    if captions is not None and len(captions) != len(gt):
        raise ShapeError(
            f"Expected `captions` to have one caption per GT box ({len(gt)}), got {len(captions)}"
        )
    if ax is None and path is None:
        raise ValueError("Expected `path` or `ax` to be given, got neither")
    if ax is None:
        from matplotlib.figure import Figure

        ax = Figure(figsize=(6.0, 7.0)).add_axes((0.12, 0.2, 0.84, 0.75))
    _draw_boxes(ax, gt, gl, predicted=False)
    _draw_boxes(ax, pb, pl, predicted=True)
    _draw_ego(ax)
    _annotate(ax, gt, captions, max_captions)
    _decorate(ax, np.concatenate([gl, pl]).astype(np.int64), extent, title)
    if path is not None:
        with atomic_open(Path(path), "wb") as handle:
            ax.figure.savefig(handle, format="png", dpi=dpi)
    return ax


def _annotate(ax: Any, gt: np.ndarray, captions: Sequence[str] | None, limit: int) -> None:
    if not captions or limit <= 0 or not len(gt):
        return
    order = np.argsort(np.hypot(gt[:, 0], gt[:, 1]), kind="stable")[:limit]
    lines = []
    for number, i in enumerate(order, start=1):
        ax.annotate(
            str(number),
            (-gt[i, 1], gt[i, 0]),
            xytext=(4, 4),
            textcoords="offset points",
            fontsize=9,
            weight="bold",
        )
        lines.append(textwrap.fill(f"{number}: {captions[i]}", width=80))
    ax.figure.text(0.04, 0.015, "\n".join(lines), fontsize=8, va="bottom", ha="left")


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
