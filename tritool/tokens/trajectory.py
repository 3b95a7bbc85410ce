"""Ego trajectories for policy training: past and future ego poses expressed in the current ego frame."""

from __future__ import annotations

import numpy as np

from tritool.geometry.se3 import invert_T, yaw_of


def frame_rate_hz(timestamps_ns: list[int]) -> float:
    if len(timestamps_ns) < 2:
        return 0.0
    return 1e9 / float(np.median(np.diff(np.asarray(timestamps_ns, dtype=np.int64))))


def relative_trajectory(T_world_ego: np.ndarray, i: int, past: int, future: int) -> dict[str, np.ndarray]:
    """Poses (F, 4, 4) of one scene in time order; frame i is "now".

    Returns xy (past+1+future, 2) metres and yaw (past+1+future,) radians of frames i-past .. i+future in
    the ego frame of frame i (x forward, y left), and valid (bool) where such a frame exists.
    Offsets are frame steps at the source's rate: index k of the arrays is step k - past.
    """
    n = T_world_ego.shape[0]
    T_now_world = invert_T(T_world_ego[i])
    steps = past + 1 + future
    xy = np.zeros((steps, 2))
    yaw = np.zeros(steps)
    valid = np.zeros(steps, dtype=bool)
    for k in range(steps):
        j = i - past + k
        if 0 <= j < n:
            T = T_now_world @ T_world_ego[j]
            xy[k] = T[:2, 3]
            yaw[k] = yaw_of(T)
            valid[k] = True
    return {"xy": xy, "yaw": yaw, "valid": valid}
