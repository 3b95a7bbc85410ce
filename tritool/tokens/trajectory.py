"""Ego trajectories for policy training: past and future ego poses sampled in time (SPEC §1 Trajectories).

Waypoint k of a row whose frame is at t0 lies at exactly `t0 + (k - past_steps) * dt_ns`, whatever the
source's frame rate and whichever frames were dropped at ingest. The ego pose there is interpolated
(`tritool.geometry.se3.interpolate_T`: slerp on the rotation, linear on the translation) between the two
frames around that time; it is valid only where a frame lies exactly at that time, or where frames lie
on both sides of it no more than `tolerance_ns` apart. Nothing is extrapolated past the first or last
frame. Poses are expressed in the ego frame at t0 (x forward, y left; yaw counter-clockwise positive).
"""

from __future__ import annotations

import numpy as np

from tritool.geometry.se3 import interpolate_T, invert_T

DEFAULT_DT_NS = 100_000_000  # 0.1 s: the paper's 10 Hz waypoints
# Default tolerance: 2.5 median frame intervals of the scene. One dropped frame (two intervals between the
# frames around it) is bridged, even with jittery stamps; two dropped frames in a row (three intervals)
# are not, nor any longer gap. It scales with the source, so a 2 Hz keyframe log and a 20 Hz log are both
# sampled at 10 Hz between their consecutive frames.
TOLERANCE_INTERVALS = 2.5
TOLERANCE_RULE = ("valid where a frame lies exactly at the waypoint's time, or the frames just before and just "
                  "after it are at most tolerance_ns apart (default: 2.5 x the scene's median frame interval); "
                  "never extrapolated")
INTERPOLATION = "ego pose between the two frames around each time: slerp on the rotation, linear on the translation"


def frame_rate_hz(timestamps_ns) -> float:
    """Median frame rate (Hz) of stamps (F,) int64 ns; 0.0 for fewer than two frames."""
    ts = np.asarray(timestamps_ns, dtype=np.int64)
    if ts.size < 2:
        return 0.0
    return 1e9 / float(np.median(np.diff(ts)))


def default_tolerance_ns(timestamps_ns) -> int:
    """TOLERANCE_INTERVALS x the median frame interval of stamps (F,) int64 ns; 0 for fewer than two frames
    (then only the frame's own time has a pose)."""
    ts = np.asarray(timestamps_ns, dtype=np.int64)
    if ts.size < 2:
        return 0
    return int(round(TOLERANCE_INTERVALS * float(np.median(np.diff(ts)))))


def _check(timestamps_ns, T_world_ego) -> tuple[np.ndarray, np.ndarray]:
    ts = np.asarray(timestamps_ns)
    if ts.ndim != 1 or ts.size == 0 or not np.issubdtype(ts.dtype, np.integer):
        raise ValueError(f"timestamps_ns must be a non-empty (F,) integer array, got {ts.dtype} {ts.shape}")
    ts = ts.astype(np.int64)
    T = np.asarray(T_world_ego, dtype=np.float64)
    if T.shape != (ts.size, 4, 4):
        raise ValueError(f"T_world_ego must be ({ts.size}, 4, 4) for {ts.size} timestamps, got {T.shape}")
    if ts.size > 1 and not (np.diff(ts) > 0).all():
        k = int(np.flatnonzero(np.diff(ts) <= 0)[0])
        raise ValueError(f"timestamps must increase strictly: frame {k + 1} at {ts[k + 1]} ns follows {ts[k]} ns")
    return ts, T


def _poses_at(ts: np.ndarray, T: np.ndarray, t_ns: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """T_world_ego (S, 4, 4) at times t_ns (S,) by the rule above, and valid (S,); identity where invalid."""
    i = np.searchsorted(ts, t_ns, side="right") - 1  # last frame at or before each time
    before, after = np.clip(i, 0, ts.size - 1), np.clip(i + 1, 0, ts.size - 1)
    exact = (i >= 0) & (ts[before] == t_ns)
    span = ts[after] - ts[before]  # int64: exact
    between = ~exact & (i >= 0) & (i + 1 < ts.size) & (span <= tolerance_ns)
    out = np.broadcast_to(np.eye(4), (t_ns.size, 4, 4)).copy()
    out[exact] = T[before[exact]]  # a frame's own pose as stored, not through a quaternion round trip
    if between.any():
        alpha = (t_ns[between] - ts[before[between]]) / span[between]  # int differences, then one division
        out[between] = interpolate_T(T[before[between]], T[after[between]], alpha)
    return out, exact | between


def sample_trajectory(timestamps_ns, T_world_ego, t0_ns: int, past_steps: int, future_steps: int,
                      dt_ns: int = DEFAULT_DT_NS, tolerance_ns: int | None = None) -> dict[str, np.ndarray]:
    """The ego trajectory around t0 at exact times, in the ego frame at t0.

    timestamps_ns (F,) int64, strictly increasing; T_world_ego (F, 4, 4) the ego pose at each of them.
    Returns, with S = past_steps + 1 + future_steps and waypoint k at t_ns[k] = t0 + (k - past_steps) * dt:
    xy (S, 2) float64 metres (x forward, y left), yaw (S,) float64 radians (counter-clockwise positive,
    in [-pi, pi]), valid (S,) bool, t_ns (S,) int64. Invalid waypoints hold xy = 0, yaw = 0.
    tolerance_ns: the longest span between the two frames around a time that is interpolated across
    (None: default_tolerance_ns of these stamps). t0 itself must have a pose by that rule (ValueError).
    """
    ts, T = _check(timestamps_ns, T_world_ego)
    if dt_ns <= 0 or past_steps < 0 or future_steps < 0:
        raise ValueError(f"need dt_ns > 0 and steps >= 0, got dt_ns={dt_ns}, past={past_steps}, future={future_steps}")
    tol = default_tolerance_ns(ts) if tolerance_ns is None else int(tolerance_ns)
    t_ns = int(t0_ns) + (np.arange(past_steps + 1 + future_steps, dtype=np.int64) - past_steps) * np.int64(dt_ns)
    T_world_t, valid = _poses_at(ts, T, t_ns, tol)
    if not valid[past_steps]:
        raise ValueError(f"no ego pose at t0 = {int(t0_ns)} ns (frames span {ts[0]} .. {ts[-1]} ns, "
                         f"tolerance {tol} ns)")
    T_now_t = invert_T(T_world_t[past_steps]) @ T_world_t
    xy = np.where(valid[:, None], T_now_t[:, :2, 3], 0.0)
    yaw = np.where(valid, np.arctan2(T_now_t[:, 1, 0], T_now_t[:, 0, 0]), 0.0)  # heading of the x axis (yaw_of)
    return {"xy": xy, "yaw": yaw, "valid": valid, "t_ns": t_ns}
