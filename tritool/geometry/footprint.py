"""Oriented rectangles on the ground plane (an ego footprint, an object box seen from above) and their overlap.

A rectangle is given by a reference point (x, y), a heading yaw (counter-clockwise from +x) and its extent
along its own axes: `front` metres ahead of the reference point, `rear` behind it, `width` across (centred).
An object box centred on its reference point has front = rear = length / 2. Overlap is the separating-axis
test on the four edge normals; rectangles that only touch (or are closer than `margin` apart, when margin < 0)
do not overlap. Everything is numpy, vectorised over leading axes.
"""

from __future__ import annotations

import numpy as np


def rectangle_corners(xy, yaw, front, rear, width) -> np.ndarray:
    """xy (..., 2), yaw (...), front / rear / width (scalars or (...)) -> corners (..., 4, 2) counter-clockwise
    from the front-right corner: front-right, front-left, rear-left, rear-right."""
    xy = np.asarray(xy, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    f, r, h = (np.asarray(v, dtype=np.float64)[..., None] for v in (front, rear, np.asarray(width) / 2.0))
    lon = np.concatenate([f, f, -r, -r], axis=-1) * np.ones_like(c)  # (..., 4) along the heading
    lat = np.concatenate([-h, h, h, -h], axis=-1) * np.ones_like(c)  # across, + left
    x = xy[..., 0:1] + lon * c - lat * s
    y = xy[..., 1:2] + lon * s + lat * c
    return np.stack([x, y], axis=-1)


def rectangles_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Corners a (..., 4, 2) and b (..., 4, 2) (rectangles, broadcast against each other) -> (...) bool: True
    where the interiors overlap by more than `margin` metres on every separating axis."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a, b = np.broadcast_arrays(a, b)
    out = np.ones(a.shape[:-2], dtype=bool)
    for rect in (a, b):
        for i in (0, 1):  # two edge directions per rectangle
            edge = rect[..., i + 1, :] - rect[..., i, :]
            n = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)
            n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
            pa = (a * n[..., None, :]).sum(-1)  # (..., 4)
            pb = (b * n[..., None, :]).sum(-1)
            gap = np.minimum(pa.max(-1), pb.max(-1)) - np.maximum(pa.min(-1), pb.min(-1))
            out &= gap > margin
    return out
