"""Planning scenarios: street scenes whose future ego motion the cameras reveal but the past does not.

Every scene is a street of `scene.populate_street` (buildings, parked cars, lamp posts) with an ego that
starts at arclength s = 0 at t = 0 and drives at a speed v of 8-12 m/s. The only moving car is the scenario's
lead car: traffic in the other lanes (`traffic=True`) is off by default, because with the few dozen training
scenes a CPU benchmark affords, a small policy learns "a car ahead, so brake" from oncoming cars (measured:
cruise and lane-change scenes got braking trajectories) instead of the lead car's gap and brake lights.
Anchor times (where a planner is asked for the next 5 s from the last 1 s) are the frames
`anchor_frames(n_frames)` = 10 .. n_frames - 51, i.e. t0 in [t_first, t_last] = [1.0, (n_frames - 51) / 10] s
(`anchor_window`). Each scenario times its event so that the ego's manoeuvre starts after the last anchor
(`MANEUVER_AFTER_LAST_ANCHOR_S` or later: the last second before every t0 is plain driving at constant speed,
so the past never shows it) and within the 5 s after the first anchor, while the cue that announces it is
visible at every anchor:

- `cruise`: constant speed on a straight or gently, constantly curved road (the past predicts the future);
  half of them follow a lead car at 14-40 m that keeps the ego's speed (brake lights off).
- `curve_left` / `curve_right`: a straight road that turns into an arc of radius 30-60 m starting 18-30 m
  ahead of the ego at t_first (and still ahead at t_last + 0.1 s); the ego keeps its lane (the road geometry
  drives it) at min(v, sqrt(2.5 R)) m/s.
- `lead_brake`: a lead car 14-26 m ahead at the ego's speed brakes at t_b = 0.3 s .. t_first - 0.1 s (brake
  lights on from then: on at every anchor) at 1.5-3.5 m/s^2 to a stop; the ego brakes from t_last + 0.1 ..
  t_last + 0.9 s at the constant deceleration (<= 6.5 m/s^2) that stops it 2-3.5 m behind the lead car (the
  lead car's motion drives it; checked collision-free).
- `obstacle`: road-works barrier in the ego lane; the ego acts at t_m = t_last + 0.2 .. t_last + 1.0 s, when
  the barrier is 22-28 m ahead (so 34-52 m ahead at t_first): it either stops 2-3 m before it (2-lane roads)
  or changes into its other lane over 2.5-3.5 s (4-lane roads, that lane kept free of traffic), with the ego's
  swept footprint checked clear of the barrier (`EGO_FRONT_M`, `EGO_REAR_M`, `EGO_WIDTH_M`).

`info["params"]["maneuver_start_s"]` is when the ego's motion starts to differ from the past's (None for
cruise) and `decisive_objects` the boxes a planner must not hit (lead car, barrier), whose poses the planning
set records at every frame.

Ego motion is a tabulated profile s(t), l(t) (1 ms steps, linear interpolation) on the road of the scene:
`ProfileTrajectory` has the interface of `scene.Trajectory`; the ego's yaw is the road heading plus the
angle of its lateral motion, atan2(dl/dt, ds/dt (1 - kappa l)). Everything random comes from
`numpy.random.default_rng([seed, index, 0x91A7])`; nothing reads the clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from tritool.errors import TritoolError
from tritool.geometry.se3 import make_T

from .scene import (BASE_TIMESTAMP_NS, FRAME_PERIOD_NS, Box, EgoPoseInTime, Road, SceneSpec, _car_box, _jitter, _Rz,
                    populate_street, random_look)

PLANNING_SCENARIOS: tuple[str, ...] = ("cruise", "curve_left", "curve_right", "lead_brake", "obstacle")
VISION_SCENARIOS: tuple[str, ...] = ("curve_left", "curve_right", "lead_brake", "obstacle")
PAST_STEPS = 10  # 1 s at 10 Hz
FUTURE_STEPS = 50  # 5 s at 10 Hz
PLANNING_FRAMES = 71  # eleven anchors: frames 10..20 (t0 = 1.0 .. 2.0 s); 7.1 s per scene
EGO_FRONT_M = 3.7  # ego reference point (rear axle) to its front bumper
EGO_REAR_M = 1.0  # reference point to the rear bumper
EGO_WIDTH_M = 1.9
EGO_FOOTPRINT = (EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M)  # (front, rear, width): tritool.geometry.footprint
MANEUVER_AFTER_LAST_ANCHOR_S = 0.1  # the earliest manoeuvre start after the last anchor's t0
PROFILE_DT_S = 0.001
_FRAME_S = FRAME_PERIOD_NS / 1e9


def anchor_frames(n_frames: int) -> list[int]:
    """Frames with 1 s of past and 5 s of future inside a scene of n_frames frames at 10 Hz."""
    return list(range(PAST_STEPS, n_frames - FUTURE_STEPS))


def anchor_window(n_frames: int) -> tuple[float, float]:
    """(t_first, t_last): the first and the last anchor time (s since the scene start)."""
    frames = anchor_frames(n_frames)
    return frames[0] * _FRAME_S, frames[-1] * _FRAME_S


# ------------------------------------------------------------------------------------------ profiles
def _time_grid(n_frames: int) -> np.ndarray:
    """Profile times (s): from 1 s before the first frame to 1 s after the last camera of the last frame."""
    t_end = (n_frames - 1) * FRAME_PERIOD_NS / 1e9 + 1.0
    return np.arange(int(round((t_end + 1.0) / PROFILE_DT_S)) + 1) * PROFILE_DT_S - 1.0


def integrate_speed(t: np.ndarray, v0: float, accel: np.ndarray, s0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Speeds and arclengths on the grid t (uniform) from the accelerations there (m/s^2); speeds stop at 0.

    The profile is anchored at t = 0 (s(0) = s0, v(t <= 0) = v0 with accel ignored before 0)."""
    dt = float(t[1] - t[0])
    i0 = int(np.argmin(np.abs(t)))
    a = np.where(np.arange(len(t)) >= i0, accel, 0.0)
    if (a > 0).any():  # speeding up after a stop needs the step-by-step clip
        v = np.empty_like(t)
        v[: i0 + 1] = v0
        for i in range(i0, len(t) - 1):
            v[i + 1] = max(v[i] + a[i] * dt, 0.0)
    else:  # braking only: the speed falls monotonically, so clipping the running sum is the same thing
        v = np.maximum(v0 + np.concatenate([[0.0], np.cumsum(a[:-1] * dt)]), 0.0)
    ds = 0.5 * (v[1:] + v[:-1]) * dt
    s = np.concatenate([[0.0], np.cumsum(ds)])
    return v, s - s[i0] + s0


def smoothstep5(x: np.ndarray) -> np.ndarray:
    """Quintic 0 -> 1 on [0, 1] with zero first and second derivatives at both ends (lane changes)."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x * x)


@dataclass(frozen=True, eq=False)
class ProfileTrajectory(EgoPoseInTime):
    """The ego along tabulated s(t), l(t) on `road` (same interface as scene.Trajectory)."""

    road: Road
    t: np.ndarray  # (G,) seconds since base_timestamp_ns, uniform
    s: np.ndarray  # (G,) arclength
    l: np.ndarray  # (G,) lateral offset (+ left)
    T_world_road: np.ndarray = field(default_factory=lambda: np.eye(4))
    base_timestamp_ns: int = BASE_TIMESTAMP_NS

    def _check(self, t: float) -> float:
        t = float(t)
        if not (self.t[0] <= t <= self.t[-1]):
            raise TritoolError(f"time {t:.3f} s is outside the scene's motion profile [{self.t[0]:.1f}, {self.t[-1]:.1f}] s")
        return t

    def s_at(self, t: float) -> float:
        return float(np.interp(self._check(t), self.t, self.s))

    def lateral_at(self, t: float) -> float:
        return float(np.interp(self._check(t), self.t, self.l))

    def speed_at(self, t: float) -> float:
        """ds/dt (m/s of arclength along the centreline)."""
        return float(np.interp(self._check(t), self.t, np.gradient(self.s, self.t)))

    def T_road_ego(self, t: float) -> np.ndarray:
        t = self._check(t)
        s = float(np.interp(t, self.t, self.s))
        l = float(np.interp(t, self.t, self.l))
        i = min(max(int(np.searchsorted(self.t, t)) , 1), len(self.t) - 1)
        dt = self.t[i] - self.t[i - 1]
        s_dot = (self.s[i] - self.s[i - 1]) / dt
        l_dot = (self.l[i] - self.l[i - 1]) / dt
        x, y, h = self.road.point(s, l)
        kappa = float(self.road.curvature(s))
        yaw = float(h) + float(np.arctan2(l_dot, s_dot * (1.0 - kappa * l)))
        return make_T(_Rz(yaw), [float(x), float(y), 0.0])


@dataclass(frozen=True, eq=False)
class ProfileMover:
    """A car along a tabulated arclength s(t) at lateral offset l, facing +s; brake lights from t_brake."""

    box: Box
    t: np.ndarray
    s: np.ndarray
    lateral: float
    t_brake: float | None = None

    def s_at(self, t: float) -> float:
        return float(np.interp(float(t), self.t, self.s))

    def box_at(self, road: Road, t: float) -> Box:
        s = self.s_at(t)
        x, y, h = road.point(s, self.lateral)
        tex = {"brake": self.t_brake is not None and float(t) >= self.t_brake}
        return Box(self.box.kind, (float(x), float(y), self.box.size[2] / 2.0), self.box.size, float(h),
                   self.box.color, tex, self.box.tex_seed)


# ------------------------------------------------------------------------------------------ scenes
def _road(rng, kappa: float = 0.0, curve_start: float | None = None) -> Road:
    n_lanes = int(rng.choice([2, 4]))
    return Road(kappa=kappa, curve_start=curve_start, n_lanes=n_lanes, lane_width=float(rng.uniform(3.3, 3.7)),
                parking_width=float(rng.uniform(2.2, 2.6)), sidewalk_width=float(rng.uniform(2.5, 4.0)))


def make_planning_scene(seed: int, index: int, scenario: str, name: str | None = None,
                        n_frames: int = PLANNING_FRAMES, traffic: bool = False) -> tuple[SceneSpec, dict]:
    """Scene `index` of the planning set of `seed`, of the given scenario.

    Returns (SceneSpec with a ProfileTrajectory, info: scenario, parameters, anchor frames)."""
    if scenario not in PLANNING_SCENARIOS:
        raise TritoolError(f"unknown planning scenario {scenario!r}; have {', '.join(PLANNING_SCENARIOS)}")
    if n_frames < PAST_STEPS + 1 + FUTURE_STEPS:
        raise TritoolError(f"planning scenes need >= {PAST_STEPS + 1 + FUTURE_STEPS} frames (1 s past, 5 s future "
                           f"at 10 Hz), got {n_frames}")
    rng = np.random.default_rng([int(seed), int(index), 0x91A7])
    name = name or f"plan-{index:04d}"
    t = _time_grid(n_frames)
    t_first, t_last = anchor_window(n_frames)
    t_act = t_last + MANEUVER_AFTER_LAST_ANCHOR_S  # the earliest manoeuvre start
    v = float(rng.uniform(8.0, 12.0))
    params: dict = {"maneuver_start_s": None}
    movers: list = []
    extra_boxes: list[Box] = []
    accel = np.zeros_like(t)
    lateral_profile = None

    if scenario == "cruise":
        kappa = 0.0 if rng.random() < 0.5 else float(rng.choice([-1.0, 1.0]) * rng.uniform(1 / 700, 1 / 260))
        road = _road(rng, kappa)
    elif scenario in ("curve_left", "curve_right"):
        radius = float(rng.uniform(30.0, 60.0))
        v = min(v, float(np.sqrt(2.5 * radius)))  # lateral acceleration <= 2.5 m/s^2 in the bend
        # curve start ahead of the ego at the first anchor; the ego reaches it after the last anchor
        ahead = max(float(rng.uniform(18.0, 30.0)), v * (t_act - t_first) + 1.0)
        road = _road(rng, (1.0 if scenario == "curve_left" else -1.0) / radius, v * t_first + ahead)
        params.update(radius_m=radius, curve_start_s=road.curve_start, curve_ahead_at_first_anchor_m=ahead,
                      maneuver_start_s=road.curve_start / v)
    else:
        road = _road(rng)
    ego_lane = int(rng.integers(road.n_lanes // 2))
    l0 = road.lane_center(ego_lane)
    traffic_lanes = [k for k in range(road.n_lanes // 2) if k != ego_lane] + [-(j + 1) for j in range(road.n_lanes // 2)]

    if scenario == "cruise" and rng.random() < 0.5:
        car = _car_box(rng, int(rng.integers(2**31)))
        gap = float(rng.uniform(14.0, 40.0))  # as close as braking lead cars get: the brake lights tell them apart
        movers.append(ProfileMover(car, t, gap + v * t, l0, t_brake=None))
        params.update(lead_gap_m=gap)
    elif scenario == "lead_brake":
        car = _car_box(rng, int(rng.integers(2**31)))
        half_len = car.size[0] / 2.0
        for _ in range(200):
            gap = float(rng.uniform(14.0, 26.0))
            t_b = float(rng.uniform(0.3, t_first - 0.1))  # brake lights on at every anchor
            a_lead = float(rng.uniform(1.5, 3.5))
            t_r = float(rng.uniform(t_act, t_act + 0.8))
            clearance = float(rng.uniform(2.0, 3.5))
            lead_acc = np.where(t >= t_b, -a_lead, 0.0)
            _, s_lead = integrate_speed(t, v, lead_acc, gap)
            s_lead_stop = gap + v * t_b + v * v / (2 * a_lead)
            room = s_lead_stop - (EGO_FRONT_M + half_len + clearance) - v * t_r
            if room <= 0:
                continue
            a_ego = v * v / (2 * room)
            accel = np.where(t >= t_r, -a_ego, 0.0)
            _, s_ego = integrate_speed(t, v, accel)
            # bumper-to-bumper gap never under 1.5 m (the clearance at rest is 2-3.5 m)
            if a_ego <= 6.5 and np.min(s_lead - s_ego - EGO_FRONT_M - half_len) >= 1.5:
                break
        else:  # pragma: no cover - the ranges above admit a solution within a few draws (~1.1 on average)
            raise TritoolError(f"no collision-free lead-brake profile for seed {seed} scene {index}")
        movers.append(ProfileMover(car, t, s_lead, l0, t_brake=t_b))
        params.update(lead_gap_m=gap, lead_brake_t_s=t_b, lead_decel_mps2=a_lead, ego_reaction_s=t_r - t_b,
                      ego_brake_t_s=t_r, ego_decel_mps2=a_ego, stop_clearance_m=clearance, maneuver_start_s=t_r)
    elif scenario == "obstacle":
        depth, width = 0.8, road.lane_width - 0.4
        color = _jitter(rng, (0.95, 0.45, 0.06), 0.03)
        tex_seed = int(rng.integers(2**31))
        for _ in range(200):
            t_m = float(rng.uniform(t_act + 0.1, t_act + 0.9))  # when the ego acts
            d_m = float(rng.uniform(22.0, 28.0))  # distance (ego reference to barrier) where it acts
            s_bar = v * t_m + d_m
            if road.n_lanes < 4:
                break
            target = 1 - ego_lane
            l1 = road.lane_center(target)
            t_lc = float(rng.uniform(2.5, 3.5))
            lateral_profile = l0 + (l1 - l0) * smoothstep5((t - t_m) / t_lc)
            if _clears_box(t, v * t, lateral_profile, (s_bar, l0, depth, width)):
                break
        else:  # pragma: no cover - a few draws suffice
            raise TritoolError(f"no collision-free lane change for seed {seed} scene {index}")
        x, y, h = road.point(s_bar, l0)
        extra_boxes.append(Box("barrier", (float(x), float(y), 0.55), (depth, width, 1.1), float(h), color, {},
                               tex_seed))
        if road.n_lanes >= 4:
            traffic_lanes = [k for k in traffic_lanes if k != target]
            params.update(maneuver="lane_change", lane_change_t_s=t_m, lane_change_duration_s=t_lc,
                          target_lateral_m=l1)
        else:
            clearance = float(rng.uniform(2.0, 3.0))
            room = d_m - EGO_FRONT_M - depth / 2 - clearance
            a_ego = v * v / (2 * room)
            accel = np.where(t >= t_m, -a_ego, 0.0)
            params.update(maneuver="stop", ego_brake_t_s=t_m, ego_decel_mps2=a_ego, stop_clearance_m=clearance)
        params.update(barrier_s=s_bar, act_distance_m=d_m, maneuver_start_s=t_m)

    _, s_ego = integrate_speed(t, v, accel)
    lat = np.full_like(t, l0) if lateral_profile is None else lateral_profile
    yaw0 = float(rng.uniform(-np.pi, np.pi))
    offset = rng.uniform(-2000.0, 2000.0, size=2)
    T_world_road = make_T(_Rz(yaw0), [float(offset[0]), float(offset[1]), 0.0])
    traj = ProfileTrajectory(road, t, s_ego, lat, T_world_road, BASE_TIMESTAMP_NS + int(index) * 1_000_000_000_000)
    look = random_look(rng)
    boxes, traffic_movers = populate_street(rng, road, (-40.0, 230.0), ego_lane, v,
                                            traffic_lanes=traffic_lanes if traffic else [])
    desc = (f"synthetic planning scene, seed {seed} index {index}, scenario {scenario}, {road.n_lanes} lanes, "
            f"ego {v:.2f} m/s in lane {ego_lane}")
    spec = SceneSpec(int(index), name, road, traj, tuple(boxes + extra_boxes), tuple(traffic_movers + movers),
                     description=desc, box_cull_distance=160.0, **look)
    info = {"name": name, "scenario": scenario, "seed": [int(seed), int(index)], "ego_speed_mps": v,
            "n_lanes": road.n_lanes, "ego_lane": ego_lane, "anchor_frames": anchor_frames(n_frames),
            "params": params}
    return spec, info


def _clears_box(t: np.ndarray, s: np.ndarray, l: np.ndarray, box: tuple, margin_m: float = 0.3,
                stride: int = 20) -> bool:
    """Whether the ego footprint along (s(t), l(t)) on a straight road (heading along its motion) stays at
    least margin_m clear of the road-aligned box (s, l, length, width), every `stride` profile steps."""
    from tritool.geometry.footprint import rectangle_corners, rectangles_overlap

    s, l = s[::stride], l[::stride]
    yaw = np.arctan2(np.gradient(l), np.gradient(s))
    ego = rectangle_corners(np.stack([s, l], -1), yaw, *EGO_FOOTPRINT)
    bs, bl, length, width = box
    obj = rectangle_corners(np.array([bs, bl]), 0.0, length / 2, length / 2, width)
    return not rectangles_overlap(ego, obj, margin=-margin_m).any()


def decisive_objects(spec: SceneSpec) -> list[tuple[str, Callable[[float], Box]]]:
    """(role, box at time t (s)) of the boxes a planner must not hit: the scenario's lead car (role "lead") and
    its barrier ("obstacle"), in the road frame."""
    out: list[tuple[str, Callable[[float], Box]]] = [
        ("lead", lambda t, m=m: m.box_at(spec.road, t)) for m in spec.movers if isinstance(m, ProfileMover)]
    out += [("obstacle", lambda t, b=b: b) for b in spec.boxes if b.kind == "barrier"]
    return out


def maneuver_group(info: dict) -> str:
    """The scenario, obstacle split by its manoeuvre (obstacle-stop / obstacle-lane_change): the modes of the
    future a past-only planner has to hedge over."""
    m = info["params"].get("maneuver")
    return f"{info['scenario']}-{m}" if m else info["scenario"]


def scenario_of(index: int) -> str:
    """The scenario of scene `index` of a planning set: the five cycle, so any 5 consecutive scenes hold each once."""
    return PLANNING_SCENARIOS[int(index) % len(PLANNING_SCENARIOS)]
