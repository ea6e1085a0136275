"""The synthetic semantic-prior masks: a valid PNG (zlib checksum included) with the right pixels."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import shapely
from PIL import Image

from mta_plugin.data.synthetic import maps

TRAJECTORIES = [[(30.0, 200.0), (40.0, 205.0), (52.0, 204.0)], [(100.0, 20.0)]]


def _idat(png: bytes) -> bytes:
    """The concatenated IDAT payload of a PNG, checking every chunk's CRC."""
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    pos, data = 8, b""
    while pos < len(png):
        (length,) = struct.unpack(">I", png[pos:pos + 4])
        kind, body = png[pos + 4:pos + 8], png[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", png[pos + 8 + length:pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        if kind == b"IDAT":
            data += body
        pos += 12 + length
    return data


def test_mask_stream_is_valid_zlib_and_its_pixels_are_the_road_band() -> None:
    buffer = io.BytesIO()
    width, height = maps.write_semantic_prior(buffer, TRAJECTORIES)
    assert (width, height) == (1500, 2550)
    raw = zlib.decompress(_idat(buffer.getvalue()))  # raises if the spliced stream or its Adler-32 is wrong
    assert len(raw) == height * (1 + -(-width // 4))
    mask = np.asarray(Image.open(io.BytesIO(buffer.getvalue())))
    assert mask.shape == (height, width) and set(np.unique(mask)) == {0, 255}
    # Independent reference: shapely's distance to each trajectory, pixel (col, row) = global
    # (col * 0.1, (height - row) * 0.1), as nuscenes-devkit's MapMask maps them.
    rows, cols = np.mgrid[0:height:7, 0:width:7]
    x, y = cols * maps.MAP_RESOLUTION, (height - rows) * maps.MAP_RESOLUTION
    distance = np.min([shapely.distance(shapely.LineString(t) if len(t) > 1 else shapely.Point(t[0]),
                                        shapely.points(x.ravel(), y.ravel())).reshape(x.shape)
                       for t in TRAJECTORIES], axis=0)
    drawn = mask[rows, cols] == 255
    clear = np.abs(distance - maps.ROAD_HALF_WIDTH) > 2 * maps.MAP_RESOLUTION  # away from the edge
    assert (drawn[clear] == (distance[clear] <= maps.ROAD_HALF_WIDTH)).all()
    assert drawn.sum() > 300


def test_adler32_of_zeros_matches_zlib() -> None:
    for start in (1, zlib.adler32(b"some bytes"), 0xFFF0FFF0):
        for count in (0, 1, 5000, 70001):
            assert maps._adler32_of_zeros(start, count) == zlib.adler32(bytes(count), start)
