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
    edges = np.roll(corners, -1, axis=0) - corners
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quadrilaterals given by their corners."""
    for axis in np.vstack([_axes(a)[:2], _axes(b)[:2]]):
        pa, pb = a @ axis, b @ axis
        if pa.max() < pb.min() or pb.max() < pa.min():
            return False
    return True


def _point_segment_distance(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    d = s1 - s0
    t = np.clip(((p - s0) @ d) / (d @ d), 0.0, 1.0)
    return np.linalg.norm(p - (s0 + t[..., None] * d), axis=-1)


def box_clearance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two boxes' outlines [m]; 0 when they overlap."""
    if boxes_overlap(a, b):
        return 0.0
    best = math.inf
    for p, q in ((a, b), (b, a)):
        for i in range(4):
            dist = _point_segment_distance(p, q[i], q[(i + 1) % 4])
            best = min(best, float(dist.min()))
    return best
