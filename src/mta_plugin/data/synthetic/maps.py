"""The ``map`` table and its semantic-prior masks for the synthetic database.

nuscenes-devkit's ``NuScenes`` refuses a database without ``map.json`` and opens a
``MapMask`` on every map record's ``filename``. A real nuScenes map is one PNG per location,
255 on the drivable surface and 0 elsewhere, at 0.1 m per pixel (the devkit assumes that
native resolution and rescales from it), whose pixel ``(col, row)`` is the global point
``(col * 0.1, (height - row) * 0.1)`` (``MapMask.transform_matrix``). The synthetic masks
follow exactly that convention; their drivable surface is a band :data:`ROAD_HALF_WIDTH`
wide on each side of every scene's ego trajectory, so ``MapMask.is_on_mask`` is true at
every ego pose.

A 0.1 m mask of a 1.5 km synthetic town is 15,000 pixels square, almost all empty. The masks
are therefore written as 2-bit grayscale PNGs (Pillow expands the value 3 to 255 when it opens
them, as the devkit needs) row by row, so no full-size image is ever held in memory, and runs
of empty rows are spliced into the zlib stream as one pre-compressed block of
:data:`_EMPTY_BLOCK_ROWS` rows (deflate blocks after a full flush are independent), so writing a
mask costs time in proportion to its drivable rows, not to its area.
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
_EMPTY_BLOCK_ROWS = 256
"""Empty scanlines per pre-compressed deflate block."""
_ADLER_MOD = 65521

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


def _scanlines(width: int, height: int, patches: list[tuple[int, int, np.ndarray]]) -> Iterator[bytes | int]:
    """The image's filtered scanlines top to bottom; a run of empty rows as its length (an int)."""
    by_row: dict[int, list[tuple[int, np.ndarray]]] = {}
    for row0, col0, patch in patches:
        for i, line in enumerate(patch):
            by_row.setdefault(row0 + i, []).append((col0, line))
    run = 0
    for r in range(height):
        if r not in by_row:
            run += 1
            continue
        if run:
            yield run
            run = 0
        row = np.zeros(width, dtype=bool)
        for col0, line in by_row[r]:
            stop = min(width, col0 + len(line))
            row[col0:stop] |= line[: stop - col0]
        yield _pack_2bit(row)
    if run:
        yield run


class _ZlibRows:
    """A zlib stream of scanlines in which runs of empty (all-zero) rows are spliced in compressed.

    Args:
        row_bytes: Bytes per filtered scanline (filter byte included).
    """

    def __init__(self, row_bytes: int) -> None:
        self.row_bytes = row_bytes
        self.parts = [b"\x78\x01"]  # zlib header: deflate, 32 KiB window, fastest
        self.adler = 1
        self.compressor = zlib.compressobj(1, zlib.DEFLATED, -15)
        self._empty_block: bytes | None = None

    def rows(self, data: bytes) -> None:
        """Append scanlines given as bytes."""
        self.parts.append(self.compressor.compress(data))
        self.adler = zlib.adler32(data, self.adler)

    def empty_rows(self, count: int) -> None:
        """Append ``count`` all-zero scanlines."""
        blocks, rest = divmod(count, _EMPTY_BLOCK_ROWS)
        if blocks:
            # A full flush ends the stream so far on a byte boundary and resets the history, so
            # independent deflate blocks may follow.
            self.parts.append(self.compressor.flush(zlib.Z_FULL_FLUSH))
            self.parts.append(self.empty_block() * blocks)
            self.adler = _adler32_of_zeros(self.adler, blocks * _EMPTY_BLOCK_ROWS * self.row_bytes)
        if rest:
            self.rows(bytes(rest * self.row_bytes))

    def empty_block(self) -> bytes:
        """Raw deflate blocks of :data:`_EMPTY_BLOCK_ROWS` zero rows, ending byte-aligned."""
        if self._empty_block is None:
            compressor = zlib.compressobj(1, zlib.DEFLATED, -15)
            zeros = bytes(_EMPTY_BLOCK_ROWS * self.row_bytes)
            self._empty_block = compressor.compress(zeros) + compressor.flush(zlib.Z_FULL_FLUSH)
        return self._empty_block

    def finish(self) -> bytes:
        """The whole zlib stream (final block and Adler-32 trailer)."""
        self.parts.append(self.compressor.flush())
        self.parts.append(struct.pack(">I", self.adler))
        return b"".join(self.parts)


def _adler32_of_zeros(adler: int, count: int) -> int:
    """``zlib.adler32(bytes(count), adler)`` in O(1): zeros leave ``a`` and add ``count * a`` to ``b``."""
    a, b = adler & 0xFFFF, adler >> 16
    return (((b + count * a) % _ADLER_MOD) << 16) | a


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
    stream = _ZlibRows(1 + -(-width // 4))
    for line in _scanlines(width, height, _road_patches(trajectories, height)):
        if isinstance(line, int):
            stream.empty_rows(line)
        else:
            stream.rows(line)
    _chunk(handle, b"IDAT", stream.finish())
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
