"""Planar geometry of vehicle boxes: corners, overlap and box-to-box clearance (pure numpy)."""

from __future__ import annotations

import math

import numpy as np


def box_corners(cx: float, cy: float, yaw: float, length: float, width: float) -> np.ndarray:
    """Corners (4 x 2) of a box centred at (cx, cy) with heading yaw [m, m, rad, m, m]."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([cx, cy])


def _axes(corners: np.ndarray) -> np.ndarray:
    """Unit normals of the first two edges of a rectangle (the other two are parallel)."""
    e = corners[1:3] - corners[0:2]
    n = np.stack([-e[:, 1], e[:, 0]], axis=1)
    return n / np.sqrt((n * n).sum(axis=1, keepdims=True))


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two rectangles given by their corners (4 x 2 each)."""
    axes = np.concatenate([_axes(a), _axes(b)])  # (4, 2)
    pa, pb = a @ axes.T, b @ axes.T  # projections (4 corners, 4 axes)
    separated = (pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))
    return not bool(separated.any())


def box_clearance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two boxes' outlines [m]; 0 when they overlap.

    For disjoint convex polygons the minimum is reached between a corner of one and an edge of
    the other: all 2 x 4 x 4 corner-edge distances are evaluated at once.
    """
    if boxes_overlap(a, b):
        return 0.0
    pts = np.stack([a, b])  # corners of each box
    seg0 = np.stack([b, a])  # edges of the other box: seg0 -> seg1
    d = np.roll(seg0, -1, axis=1) - seg0  # (2, 4, 2)
    w = pts[:, :, None, :] - seg0[:, None, :, :]  # (2, 4 corners, 4 edges, 2)
    t = np.clip((w * d[:, None]).sum(-1) / (d * d).sum(-1)[:, None], 0.0, 1.0)
    r = w - t[..., None] * d[:, None]
    return float(np.sqrt((r * r).sum(-1).min()))


def _corners_py(cx: float, cy: float, yaw: float, length: float, width: float):
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    return [(cx + c * lx - s * ly, cy + s * lx + c * ly)
            for lx, ly in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]


def _point_rect_distance(px: float, py: float, cx: float, cy: float, c: float, s: float,
                         hl: float, hw: float) -> float:
    dx, dy = px - cx, py - cy
    lx, ly = abs(c * dx + s * dy) - hl, abs(-s * dx + c * dy) - hw
    return math.hypot(max(lx, 0.0), max(ly, 0.0))


def rect_clearance(a: tuple[float, float, float, float, float],
                   b: tuple[float, float, float, float, float]) -> float:
    """:func:`box_clearance` of two boxes given as (cx, cy, yaw, length, width), in plain floats.

    Disjoint convex polygons are closest at a corner of one of them, so the clearance is the
    smallest corner-to-rectangle distance; boxes close enough to touch are first tested for
    overlap (separating axes).
    """
    (ax, ay, ayaw, al, aw), (bx, by, byaw, bl, bw) = a, b
    reach = 0.5 * (math.hypot(al, aw) + math.hypot(bl, bw))
    if math.hypot(bx - ax, by - ay) <= reach and boxes_overlap(
            box_corners(ax, ay, ayaw, al, aw), box_corners(bx, by, byaw, bl, bw)):
        return 0.0
    ca, sa, cb, sb = math.cos(ayaw), math.sin(ayaw), math.cos(byaw), math.sin(byaw)
    best = min(_point_rect_distance(px, py, bx, by, cb, sb, bl / 2, bw / 2)
               for px, py in _corners_py(ax, ay, ayaw, al, aw))
    return min(best, min(_point_rect_distance(px, py, ax, ay, ca, sa, al / 2, aw / 2)
                         for px, py in _corners_py(bx, by, byaw, bl, bw)))
