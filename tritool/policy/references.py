"""Learning-free references a planning result has to beat (no images, no training beyond a lookup).

- `constant_velocity`: the last past step repeated, p_k = p_0 + (k + 1) (p_0 - p_-1).
- `nearest_past`: the future of the training anchor whose past trajectory is nearest (L2 over the past
  waypoints, all in the ego frame at t0): the greedy reference of a planner that only reads the past.
- `nearest_past_per_group`: the same within each group of training anchors (the scenarios, obstacle split by
  manoeuvre): K futures that hedge across the modes without knowing which one comes; with as many groups as
  samples, minADE_K of this hedge is what a policy can reach without vision.
"""

from __future__ import annotations

import numpy as np


def constant_velocity(past_xy: np.ndarray, future_steps: int) -> np.ndarray:
    """past_xy (N, P+1, 2), the last at t0 -> (N, future_steps, 2)."""
    past_xy = np.asarray(past_xy, dtype=np.float64)
    p0, step = past_xy[:, -1], past_xy[:, -1] - past_xy[:, -2]
    k = np.arange(1, future_steps + 1, dtype=np.float64)
    return p0[:, None] + k[None, :, None] * step[:, None]


def _distances(query_past: np.ndarray, bank_past: np.ndarray) -> np.ndarray:
    q = np.asarray(query_past, dtype=np.float64).reshape(len(query_past), -1)
    b = np.asarray(bank_past, dtype=np.float64).reshape(len(bank_past), -1)
    return np.sqrt(np.maximum((q * q).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * q @ b.T, 0.0))


def nearest_past(query_past: np.ndarray, bank_past: np.ndarray) -> np.ndarray:
    """(N,) index into the bank of the nearest past (the first of equals)."""
    return np.argmin(_distances(query_past, bank_past), axis=1)


def nearest_past_per_group(query_past: np.ndarray, bank_past: np.ndarray, bank_group) -> tuple[np.ndarray, list]:
    """((N, G) bank indices: the nearest past within each group, groups in sorted order)."""
    groups = sorted(set(bank_group))
    g = np.asarray(bank_group)
    d = _distances(query_past, bank_past)
    out = np.empty((d.shape[0], len(groups)), dtype=np.int64)
    for j, name in enumerate(groups):
        members = np.flatnonzero(g == name)
        out[:, j] = members[np.argmin(d[:, members], axis=1)]
    return out, groups
