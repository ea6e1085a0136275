"""Rotated 3D IoU in exact rational arithmetic: the reference for the float64 implementation.

Every float64 input (centre, size, and ``math.cos`` / ``math.sin`` of the yaw, as the
float implementation uses them) becomes a ``fractions.Fraction``; the BEV corners, the
Sutherland-Hodgman clipping, the shoelace area and the IoU are then exact. shapely is
not used here: GEOS was seen to return a wrong intersection on edge-touching pairs.
"""

from __future__ import annotations

import math
from fractions import Fraction

Point = tuple[Fraction, Fraction]


def _corners(box) -> list[Point]:
    x, y, _, w, length, _, yaw = (Fraction(float(v)) for v in box[:7])
    c, s = Fraction(math.cos(float(box[6]))), Fraction(math.sin(float(box[6])))
    hl, hw = length / 2, w / 2
    local = [(hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw)]  # counter-clockwise
    return [(x + u * c - v * s, y + u * s + v * c) for u, v in local]


def _side(a: Point, b: Point, p: Point) -> Fraction:
    return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])


def _clip(subject: list[Point], a: Point, b: Point) -> list[Point]:
    """Keep the part of ``subject`` left of (or on) the directed line ``a -> b``."""
    out: list[Point] = []
    for i, cur in enumerate(subject):
        nxt = subject[(i + 1) % len(subject)]
        s_cur, s_nxt = _side(a, b, cur), _side(a, b, nxt)
        if s_cur >= 0:
            out.append(cur)
        if (s_cur >= 0) != (s_nxt >= 0):
            t = s_cur / (s_cur - s_nxt)
            out.append((cur[0] + t * (nxt[0] - cur[0]), cur[1] + t * (nxt[1] - cur[1])))
    return out


def _area(poly: list[Point]) -> Fraction:
    if len(poly) < 3:
        return Fraction(0)
    total = sum(p[0] * q[1] - p[1] * q[0] for p, q in zip(poly, poly[1:] + poly[:1]))
    return abs(total) / 2


def exact_iou(box_a, box_b) -> Fraction:
    """Exact rotated 3D IoU of two decoded boxes ``(x, y, z, w, l, h, yaw, ...)``."""
    clip = _corners(box_b)
    ring = _corners(box_a)
    for i in range(4):
        clip = _clip(clip, ring[i], ring[(i + 1) % 4])
        if not clip:
            return Fraction(0)
    za, zb = Fraction(float(box_a[2])), Fraction(float(box_b[2]))
    ha, hb = Fraction(float(box_a[5])), Fraction(float(box_b[5]))
    dz = min(za + ha / 2, zb + hb / 2) - max(za - ha / 2, zb - hb / 2)
    inter = _area(clip) * max(dz, Fraction(0))
    vol = [Fraction(float(b[3])) * Fraction(float(b[4])) * Fraction(float(b[5])) for b in (box_a, box_b)]
    # the exact rectangles are scaled by |(cos, sin)| (not exactly 1): use their exact areas
    scale = [Fraction(math.cos(float(b[6]))) ** 2 + Fraction(math.sin(float(b[6]))) ** 2 for b in (box_a, box_b)]
    union = vol[0] * scale[0] + vol[1] * scale[1] - inter
    return inter / union if union > 0 else Fraction(0)
