"""Planning metrics: displacement errors at horizons and collisions of the ego's swept footprint.

Waypoint k of a future is at t0 + (k + 1) dt, in the ego frame at t0 (x forward, y left).
- ADE@T: mean over the waypoints up to T seconds of the L2 distance; FDE@T: the distance at T.
- minADE_K@T: the smallest ADE@T among K trajectories (each horizon takes its own minimum, as the paper's
  formula: min_k (1/T) sum_t ||o_k^t - o^t||), minFDE_K@T likewise (`displacement_errors`).
- Collision: the ego footprint (a rectangle `front` m ahead of the reference point, `rear` behind, `width`
  across) moved along the trajectory, heading along its motion, against each object's box at the same time,
  checked at every waypoint and `substeps` - 1 poses between (ego and objects interpolated linearly), up to
  the horizon (`swept_collisions`).
"""

from __future__ import annotations

import numpy as np

from tritool.geometry.footprint import rectangle_corners, rectangles_overlap


def horizon_steps(horizons_s, dt_s: float = 0.1) -> list[int]:
    return [int(round(h / dt_s)) for h in horizons_s]


def displacement_errors(pred: np.ndarray, gt: np.ndarray, horizons_s=(1.0, 3.0, 5.0), dt_s: float = 0.1) -> dict:
    """pred (N, K, S, 2): K trajectories per case (K = 1: a single prediction), gt (N, S, 2) future waypoints.

    Returns {"1s": {"ade": (N,), "fde": (N,)}, ...}: ADE@T / FDE@T of the best of the K at each horizon on
    its own (with K = 1 the plain ADE / FDE; with K = 6 minADE_6 / minFDE_6)."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.ndim != 4 or gt.ndim != 3 or pred.shape[0] != gt.shape[0] or pred.shape[2:] != gt.shape[1:]:
        raise ValueError(f"pred (N, K, S, 2) and gt (N, S, 2) do not fit: {pred.shape} vs {gt.shape}")
    d = np.linalg.norm(pred - gt[:, None], axis=-1)  # (N, K, S)
    out = {}
    for h, n in zip(horizons_s, horizon_steps(horizons_s, dt_s)):
        if n < 1 or n > d.shape[-1]:
            raise ValueError(f"horizon {h} s is outside the {d.shape[-1]} future waypoints")
        out[f"{h:g}s"] = {"ade": d[..., :n].mean(-1).min(1), "fde": d[..., n - 1].min(1)}
    return out


def headings(xy: np.ndarray, min_step_m: float = 1e-3) -> np.ndarray:
    """Future waypoints (N, S, 2) -> heading (N, S + 1) at t0 (0: the ego frame's x axis) and at every waypoint:
    the direction of the step that reached it, the previous heading where the step is under min_step_m
    (a stopped ego keeps its heading)."""
    xy = np.asarray(xy, dtype=np.float64)
    pts = np.concatenate([np.zeros_like(xy[:, :1]), xy], 1)
    step = np.diff(pts, axis=1)
    ang = np.arctan2(step[..., 1], step[..., 0])
    moving = np.linalg.norm(step, axis=-1) >= min_step_m
    out = np.zeros((xy.shape[0], xy.shape[1] + 1))
    for k in range(xy.shape[1]):
        out[:, k + 1] = np.where(moving[:, k], ang[:, k], out[:, k])
    return out


def _lerp_angle(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    return a + w * (np.mod(b - a + np.pi, 2 * np.pi) - np.pi)


def swept_collisions(pred_xy: np.ndarray, objects: np.ndarray, valid: np.ndarray, ego: tuple[float, float, float],
                     horizon_steps_: int | None = None, substeps: int = 4) -> np.ndarray:
    """Whether the ego, driving each predicted trajectory, hits an object.

    pred_xy (N, S, 2) future waypoints; objects (N, M, S + 1, 5): per case and object, (x, y, yaw, length,
    width) of its box at t0 and at every waypoint time, in the same frame; valid (N, M) which objects exist;
    ego = (front, rear, width) of the ego footprint. Returns the first colliding waypoint (1-based, the
    substeps before it included) per case, 0 where none, (N,) int."""
    pred_xy = np.asarray(pred_xy, dtype=np.float64)
    objects = np.asarray(objects, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    N, S = pred_xy.shape[:2]
    S = S if horizon_steps_ is None else int(horizon_steps_)
    first = np.zeros(N, dtype=np.int64)
    if objects.shape[1] == 0 or not valid.any():
        return first
    pts = np.concatenate([np.zeros((N, 1, 2)), pred_xy], 1)  # (N, S + 1, 2)
    yaw = headings(pred_xy)
    front, rear, width = ego
    for k in range(1, S + 1):
        hit = np.zeros(N, dtype=bool)
        for j in range(1, substeps + 1):
            w = j / substeps
            exy = pts[:, k - 1] + w * (pts[:, k] - pts[:, k - 1])
            eyaw = _lerp_angle(yaw[:, k - 1], yaw[:, k], w)
            ego_c = rectangle_corners(exy, eyaw, front, rear, width)[:, None]  # (N, 1, 4, 2)
            o0, o1 = objects[:, :, k - 1], objects[:, :, k]
            oxy = o0[..., :2] + w * (o1[..., :2] - o0[..., :2])
            oyaw = _lerp_angle(o0[..., 2], o1[..., 2], w)
            obj_c = rectangle_corners(oxy, oyaw, o1[..., 3] / 2, o1[..., 3] / 2, o1[..., 4])  # (N, M, 4, 2)
            hit |= (rectangles_overlap(ego_c, obj_c) & valid).any(1)
        first = np.where((first == 0) & hit, k, first)
    return first
