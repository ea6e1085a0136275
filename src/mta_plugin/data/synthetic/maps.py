"""The ``map`` table and its semantic-prior masks for the synthetic database.

nuscenes-devkit's ``NuScenes`` refuses a database without ``map.json`` and opens a
``MapMask`` on every map record's ``filename``. A real nuScenes map is one PNG per location,
255 on the drivable surface and 0 elsewhere, at 0.1 m per pixel (the devkit assumes that
native resolution and rescales from it), whose pixel ``(col, row)`` is the global point
``(col * 0.1, (height - row) * 0.1)`` (``MapMask.transform_matrix``). The synthetic masks
follow exactly that convention; their drivable surface is a band :data:`ROAD_HALF_WIDTH`
wide on each side of every scene's ego trajectory, so ``MapMask.is_on_mask`` is true at
every ego pose.

A 0.1 m mask of a 1.5 km synthetic town is 15,000 pixels square. The masks are therefore
written as 2-bit grayscale PNGs (Pillow expands the value 3 to 255 when it opens them, as the
devkit needs) row by row, so no full-size image is ever held in memory; empty rows cost one
shared buffer.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

MAP_RESOLUTION = 0.1
"""Metres per pixel, the devkit's native map resolution."""
ROAD_HALF_WIDTH = 10.0
"""Metres of drivable surface on each side of an ego trajectory."""
_MARGIN = 50.0
"""Metres of mask beyond the farthest ego position."""

Trajectory = Sequence[tuple[float, float]]


def _segment_distance(xs: np.ndarray, ys: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance ``[len(ys), len(xs)]`` from grid points to a polyline ``[n, 2]`` (n >= 1)."""
    gx, gy = np.meshgrid(xs, ys)
    best = np.full(gx.shape, np.inf)
    ends = zip(path[:-1], path[1:], strict=True) if len(path) > 1 else [(path[0], path[0])]
    for a, b in ends:
        d = b - a
        length2 = float(d @ d)
        t = 0.0 if length2 == 0 else np.clip(((gx - a[0]) * d[0] + (gy - a[1]) * d[1]) / length2, 0, 1)
        best = np.minimum(best, np.hypot(gx - (a[0] + t * d[0]), gy - (a[1] + t * d[1])))
    return best


def _road_patches(trajectories: Sequence[Trajectory], height: int) -> list[tuple[int, int, np.ndarray]]:
    """``(row0, col0, drivable [rows, cols])`` around each trajectory, in image coordinates."""
    patches = []
    reach = ROAD_HALF_WIDTH + MAP_RESOLUTION
    for trajectory in trajectories:
        path = np.asarray(trajectory, dtype=np.float64).reshape(-1, 2)
        if not len(path):
            continue
        col0 = max(0, math.floor((path[:, 0].min() - reach) / MAP_RESOLUTION))
        col1 = math.ceil((path[:, 0].max() + reach) / MAP_RESOLUTION)
        row0 = max(0, math.floor(height - (path[:, 1].max() + reach) / MAP_RESOLUTION))
        row1 = min(height - 1, math.ceil(height - (path[:, 1].min() - reach) / MAP_RESOLUTION))
        xs = np.arange(col0, col1 + 1) * MAP_RESOLUTION
        ys = (height - np.arange(row0, row1 + 1)) * MAP_RESOLUTION
        patches.append((row0, col0, _segment_distance(xs, ys, path) <= ROAD_HALF_WIDTH))
    return patches


def _pack_2bit(row: np.ndarray) -> bytes:
    """One PNG scanline (filter byte 0) of 2-bit pixels: 3 where ``row`` is true, else 0."""
    values = np.zeros(-(-len(row) // 4) * 4, dtype=np.uint8)
    values[: len(row)] = row.astype(np.uint8) * 3
    packed = (values[0::4] << 6) | (values[1::4] << 4) | (values[2::4] << 2) | values[3::4]
    return b"\x00" + packed.tobytes()


def _scanlines(width: int, height: int, patches: list[tuple[int, int, np.ndarray]]) -> Iterator[bytes]:
    """The image's filtered scanlines, runs of empty rows as one block."""
    by_row: dict[int, list[tuple[int, np.ndarray]]] = {}
    for row0, col0, patch in patches:
        for i, line in enumerate(patch):
            by_row.setdefault(row0 + i, []).append((col0, line))
    empty = b"\x00" * (1 + -(-width // 4))
    run = 0
    for r in range(height):
        if r not in by_row:
            run += 1
            continue
        if run:
            yield empty * run
            run = 0
        row = np.zeros(width, dtype=bool)
        for col0, line in by_row[r]:
            stop = min(width, col0 + len(line))
            row[col0:stop] |= line[: stop - col0]
        yield _pack_2bit(row)
    if run:
        yield empty * run


def _chunk(handle: BinaryIO, kind: bytes, data: bytes) -> None:
    handle.write(struct.pack(">I", len(data)) + kind + data)
    handle.write(struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def write_semantic_prior(handle: BinaryIO, trajectories: Sequence[Trajectory]) -> tuple[int, int]:
    """Write one location's mask as a PNG to ``handle``; return its ``(width, height)``.

    Args:
        handle: A binary file open for writing.
        trajectories: Global ``(x, y)`` ego positions (metres, non-negative as in the synthetic
            towns) of each scene of the location.

    Example:
        >>> import io
        >>> from PIL import Image
        >>> buffer = io.BytesIO()
        >>> write_semantic_prior(buffer, [[(100.0, 100.0), (120.0, 100.0)]])
        (1700, 1500)
        >>> mask = Image.open(buffer)
        >>> mask.mode, mask.getpixel((1100, 1500 - 1000)), mask.getpixel((0, 0))
        ('L', 255, 0)
    """
    points = [p for path in trajectories for p in path]
    width = math.ceil((max((x for x, _ in points), default=0.0) + _MARGIN) / MAP_RESOLUTION)
    height = math.ceil((max((y for _, y in points), default=0.0) + _MARGIN) / MAP_RESOLUTION)
    handle.write(b"\x89PNG\r\n\x1a\n")
    _chunk(handle, b"IHDR", struct.pack(">IIBBBBB", width, height, 2, 0, 0, 0, 0))
    compressor = zlib.compressobj(1)
    parts = [compressor.compress(line) for line in _scanlines(width, height, _road_patches(trajectories, height))]
    parts.append(compressor.flush())
    _chunk(handle, b"IDAT", b"".join(parts))
    _chunk(handle, b"IEND", b"")
    return width, height


def map_table(
    folder: Path,
    logs: Sequence[Mapping[str, Any]],
    trajectories: Mapping[str, Sequence[Trajectory]],
    token: Callable[..., str],
) -> list[dict[str, Any]]:
    """Write one mask per location under ``folder / "maps"`` and return the ``map`` records.

    Args:
        folder: Dataset root being written (a temporary folder, renamed when complete).
        logs: The ``log`` table (each record's ``location`` picks its map).
        trajectories: Location -> ego trajectories of its scenes.
        token: The generator's deterministic token function.

    Returns:
        Records ``{token, log_tokens, category, filename}`` as in nuScenes v1.0, one per
        location that has a log, in sorted location order.
    """
    (folder / "maps").mkdir(parents=True, exist_ok=True)
    records = []
    for location in sorted({log["location"] for log in logs}):
        map_token = token("map", location)
        filename = f"maps/{map_token}.png"
        with (folder / filename).open("wb") as handle:
            write_semantic_prior(handle, trajectories.get(location, []))
        records.append(
            {
                "token": map_token,
                "log_tokens": [log["token"] for log in logs if log["location"] == location],
                "category": "semantic_prior",
                "filename": filename,
            }
        )
    return records
