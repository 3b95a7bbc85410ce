"""sample_trajectory: waypoints at exact times t0 + (k - past) * dt, interpolated poses, validity, no
extrapolation, in the ego frame at t0 (x forward, y left, yaw counter-clockwise positive). Hand cases."""

import math

import numpy as np
import pytest

from tritool.geometry.se3 import make_T
from tritool.tokens.trajectory import default_tolerance_ns, sample_trajectory

T0_NS = 1_700_000_000_000_000_000
MS = 1_000_000


def Rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


# the ego's pose in the world at t0: anywhere, heading anywhere (the result must not depend on it)
T_WORLD_START = make_T(Rz(1.1), [30.0, -12.0, 0.7])
# 1 m forward, 0.2 m left, turned 0.3 rad left (counter-clockwise seen from above)
T_START_NEXT = make_T(Rz(0.3), [1.0, 0.2, 0.0])


def test_lateral_motion_and_left_turn_hand_case():
    """xy (1, 0.2) and yaw +0.3: a flipped y (right-positive) or clockwise yaw gives (1, -0.2) / -0.3."""
    ts = np.array([T0_NS, T0_NS + 100 * MS], dtype=np.int64)
    poses = np.stack([T_WORLD_START, T_WORLD_START @ T_START_NEXT])
    tr = sample_trajectory(ts, poses, T0_NS, past_steps=0, future_steps=1)
    assert tr["valid"].tolist() == [True, True]
    assert tr["t_ns"].dtype == np.int64 and tr["t_ns"].tolist() == [T0_NS, T0_NS + 100 * MS]
    np.testing.assert_allclose(tr["xy"], [[0, 0], [1.0, 0.2]], atol=1e-12)
    np.testing.assert_allclose(tr["yaw"], [0, 0.3], atol=1e-12)

    # seen from the second frame, the first lies behind and to the right, turned 0.3 rad clockwise:
    # inv(T_START_NEXT) = (Rz(-0.3), -Rz(-0.3) @ (1, 0.2)) with cos 0.3 = 0.955336489, sin 0.3 = 0.295520207
    back = sample_trajectory(ts, poses, T0_NS + 100 * MS, past_steps=1, future_steps=0)
    assert back["valid"].tolist() == [True, True]
    np.testing.assert_allclose(back["xy"][0], [-(0.955336489 + 0.2 * 0.295520207),
                                               -(-0.295520207 + 0.2 * 0.955336489)], atol=1e-9)
    assert back["yaw"][0] == pytest.approx(-0.3, abs=1e-12)


def test_waypoint_between_frames_is_interpolated():
    """Frames 0.2 s apart, waypoint halfway: half the translation (0.5, 0.1) and half the turn (0.15 rad),
    at an exact time; a quarter of the way at 10 Hz for frames 0.4 s apart."""
    ts = np.array([T0_NS, T0_NS + 200 * MS], dtype=np.int64)
    poses = np.stack([T_WORLD_START, T_WORLD_START @ T_START_NEXT])
    tr = sample_trajectory(ts, poses, T0_NS, past_steps=0, future_steps=2)
    assert tr["valid"].tolist() == [True, True, True]
    np.testing.assert_allclose(tr["xy"], [[0, 0], [0.5, 0.1], [1.0, 0.2]], atol=1e-12)
    np.testing.assert_allclose(tr["yaw"], [0, 0.15, 0.3], atol=1e-12)

    ts4 = np.array([T0_NS, T0_NS + 400 * MS], dtype=np.int64)
    tr = sample_trajectory(ts4, poses, T0_NS, past_steps=0, future_steps=4, tolerance_ns=400 * MS)
    assert tr["valid"].all()
    np.testing.assert_allclose(tr["xy"][1], [0.25, 0.05], atol=1e-12)
    np.testing.assert_allclose(tr["yaw"], [0, 0.075, 0.15, 0.225, 0.3], atol=1e-12)


def test_dropped_frame_waypoints_stay_at_their_times():
    """10 Hz with the frame at 0.4 s dropped, x = 10 t^2 (accelerating): the waypoint after the gap is the
    0.5 s frame, not the next-but-one; the one inside the gap is interpolated between 0.3 s and 0.5 s."""
    times = [0.0, 0.1, 0.2, 0.3, 0.5, 0.6, 0.7]
    ts = np.array([T0_NS + round(t * 1000) * MS for t in times], dtype=np.int64)
    poses = np.stack([make_T(np.eye(3), [10 * t * t, 0, 0]) for t in times])
    tr = sample_trajectory(ts, poses, int(ts[3]), past_steps=1, future_steps=3)  # t0 = 0.3 s
    assert tr["t_ns"].tolist() == [T0_NS + t * MS for t in (200, 300, 400, 500, 600)]
    assert tr["valid"].all()
    x0 = 10 * 0.3 ** 2
    expected = [10 * 0.2 ** 2 - x0, 0.0, (10 * 0.3 ** 2 + 10 * 0.5 ** 2) / 2 - x0, 10 * 0.5 ** 2 - x0,
                10 * 0.6 ** 2 - x0]
    np.testing.assert_allclose(tr["xy"][:, 0], expected, atol=1e-12)
    np.testing.assert_allclose(tr["xy"][:, 1], 0, atol=1e-12)


def test_gaps_beyond_tolerance_and_ends_are_invalid():
    """Default tolerance 2.5 x the median interval (0.1 s -> 0.25 s): a 0.4 s gap is not bridged; nothing
    before the first or after the last frame (no extrapolation)."""
    times_ms = [0, 100, 200, 600, 700, 800]
    ts = np.array([T0_NS + t * MS for t in times_ms], dtype=np.int64)
    poses = np.stack([make_T(np.eye(3), [t / 100, 0, 0]) for t in times_ms])  # 1 m per 0.1 s
    assert default_tolerance_ns(ts) == 250 * MS
    tr = sample_trajectory(ts, poses, int(ts[1]), past_steps=2, future_steps=8)  # -0.1 s .. 0.9 s
    assert tr["valid"].tolist() == [False, True, True, True, False, False, False, True, True, True, False]
    np.testing.assert_allclose(tr["xy"][tr["valid"], 0], [-1, 0, 1, 5, 6, 7], atol=1e-12)
    assert (tr["xy"][~tr["valid"]] == 0).all() and (tr["yaw"][~tr["valid"]] == 0).all()
    # an explicit tolerance bridges the gap; 0 keeps only exact hits
    wide = sample_trajectory(ts, poses, int(ts[1]), 2, 8, tolerance_ns=400 * MS)
    assert wide["valid"].tolist() == [False] + [True] * 9 + [False]
    np.testing.assert_allclose(wide["xy"][4:6, 0], [2, 3], atol=1e-12)  # linear between x=1 and x=5
    exact = sample_trajectory(ts, poses, int(ts[1]), 2, 8, tolerance_ns=0)
    assert exact["valid"].tolist() == tr["valid"].tolist()
    half = sample_trajectory(ts, poses, int(ts[1]), 2, 8, dt_ns=50 * MS, tolerance_ns=0)  # 0.05 s steps
    assert half["valid"].tolist()[:5] == [True, False, True, False, True]  # 0, 0.05, .. 0.2 s


def test_20hz_scene_sampled_at_10hz():
    """Every other frame of a 20 Hz scene, 0.5 m per 0.1 s at 5 m/s: the horizon is in seconds."""
    ts = T0_NS + np.arange(40, dtype=np.int64) * 50 * MS
    poses = np.stack([make_T(np.eye(3), [0.25 * i, 0, 0]) for i in range(40)])
    tr = sample_trajectory(ts, poses, int(ts[10]), past_steps=3, future_steps=5)
    assert tr["valid"].all()
    np.testing.assert_allclose(tr["xy"][:, 0], 0.5 * (np.arange(9) - 3), atol=1e-12)
    assert (np.diff(tr["t_ns"]) == 100 * MS).all()


def test_bad_inputs():
    ts = np.array([T0_NS, T0_NS + 100 * MS, T0_NS + 100 * MS], dtype=np.int64)
    with pytest.raises(ValueError, match="increase strictly"):
        sample_trajectory(ts, np.stack([np.eye(4)] * 3), T0_NS, 1, 1)
    with pytest.raises(ValueError, match="no ego pose at t0"):
        sample_trajectory(ts[:2], np.stack([np.eye(4)] * 2), T0_NS - 1, 1, 1)
    with pytest.raises(ValueError, match=r"\(2, 4, 4\)"):
        sample_trajectory(ts[:2], np.eye(4)[None], T0_NS, 1, 1)
    one = sample_trajectory(ts[:1], np.eye(4)[None], T0_NS, 1, 1)  # one frame: only t0 itself
    assert one["valid"].tolist() == [False, True, False]
