"""Procedural street scenes: a seed -> road, buildings, cars, poles, palette and an analytic ego trajectory.

Frames. The scene is built in a *road frame* (x along the road at s = 0, y left, z up, ground z = 0); the
world frame of the logs is `T_world_road` (a per-scene yaw and offset, so world coordinates are
non-trivial like real logs). The road centreline is an arc of constant signed curvature `kappa`
(1/m, + turns left; 0 = straight), parametrised by arclength s:

    c(s) = (sin(kappa s) / kappa, (1 - cos(kappa s)) / kappa),  heading(s) = kappa s,
    left normal n(s) = (-sin(kappa s), cos(kappa s)).

A point at arclength s and lateral offset l (+ left) is c(s) + l n(s). With `curve_start = s_c` set, the
road is straight (heading 0) up to s_c and the arc of curvature kappa starts there (planning scenarios: a
curve ahead that the past trajectory does not reveal). The ego drives in a right-hand
lane at offset `lateral` with s(t) = s0 + speed * t, heading = heading(s(t)), on flat ground, so

    T_road_ego(t) = [Rz(kappa s(t)) | c(s(t)) + lateral n(s(t))],   T_world_ego(t) = T_world_road @ T_road_ego(t),

with t in seconds since the scene's `base_timestamp_ns`. Moving cars follow the same law in their lanes.
Everything random comes from `numpy.random.default_rng(seed)`; nothing reads the clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from tritool.geometry.se3 import make_T

FRAME_PERIOD_NS = 100_000_000  # 10 Hz
BASE_TIMESTAMP_NS = 1_600_000_000_000_000_000  # 2020-09-13T12:26:40Z; multiple of 1000 (µs exact)


def _Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------------ road
@dataclass(frozen=True)
class Road:
    kappa: float = 0.0  # signed curvature of the centreline (1/m), + = turning left
    # None: the arc covers every s (kappa * s is the heading). A number s_c: straight up to s_c, the arc after.
    curve_start: float | None = None
    n_lanes: int = 2  # driving lanes, half each way (right-hand traffic: the ego's lanes have l < 0)
    lane_width: float = 3.5
    parking_width: float = 2.4  # parking strip each side, between the edge line and the curb
    curb_width: float = 0.3
    sidewalk_width: float = 3.0

    @property
    def lanes_half_width(self) -> float:
        return self.n_lanes * self.lane_width / 2.0

    @property
    def half_width(self) -> float:
        """Centreline to curb face (asphalt half width)."""
        return self.lanes_half_width + self.parking_width

    @property
    def sidewalk_outer(self) -> float:
        return self.half_width + self.curb_width + self.sidewalk_width

    def lane_center(self, k: int) -> float:
        """Lateral offset of driving lane k: k = 0.. n/2-1 are the ego-direction lanes (l < 0, inner first),
        k = -1.. -n/2 the oncoming ones (l > 0)."""
        return -(k + 0.5) * self.lane_width if k >= 0 else (-k - 0.5) * self.lane_width

    def centreline(self, s):
        """Arclength s -> (x, y, heading) of the centreline, in the road frame (exact for kappa = 0 too)."""
        s = np.asarray(s, dtype=np.float64)
        k = self.kappa
        if self.curve_start is None:
            return _arc(k, s)
        sc = float(self.curve_start)
        u = np.maximum(s - sc, 0.0)  # arclength along the arc
        x, y, h = _arc(k, u)
        return np.where(s > sc, sc + x, s), np.where(s > sc, y, 0.0), h

    def heading(self, s):
        """Heading (rad, road frame) of the centreline at arclength s."""
        s = np.asarray(s, dtype=np.float64)
        if self.curve_start is None:
            return self.kappa * s
        return self.kappa * np.maximum(s - float(self.curve_start), 0.0)

    def curvature(self, s):
        """Signed curvature (1/m) of the centreline at arclength s."""
        s = np.asarray(s, dtype=np.float64)
        if self.curve_start is None:
            return np.full_like(s, self.kappa)
        return np.where(s > float(self.curve_start), self.kappa, 0.0)

    def point(self, s, l):
        """(s, l) -> road-frame (x, y) and heading of the centreline at s."""
        x, y, h = self.centreline(s)
        return x - l * np.sin(h), y + l * np.cos(h), h

    def to_road_coords(self, x, y):
        """Road-frame (x, y) -> (s, l): arclength of the closest centreline point and signed lateral offset."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        k = self.kappa
        if k == 0.0:
            return x, y
        if self.curve_start is None:
            return _arc_coords(k, x, y)
        sc = float(self.curve_start)
        # The straight part's foot point (valid for x <= s_c) and the arc's (valid where its angle is >= 0);
        # where both are valid (inside the bend) the nearer centreline wins.
        su, lu = _arc_coords(k, x - sc, y)
        arc_ok = su >= 0.0
        straight_ok = x <= sc
        use_arc = arc_ok & (~straight_ok | (np.abs(lu) < np.abs(y)))
        return np.where(use_arc, sc + su, np.minimum(x, sc)), np.where(use_arc, lu, y)


def _arc(k: float, s: np.ndarray):
    """The arc of curvature k from the origin (heading 0) at arclength s: (x, y, heading)."""
    # sin(k s)/k = s sinc(k s / pi); (1 - cos(k s))/k = 2 sin^2(k s / 2)/k = s sin(k s / 2) sinc(k s / (2 pi))
    x = s * np.sinc(k * s / np.pi)
    y = s * np.sin(k * s / 2.0) * np.sinc(k * s / (2.0 * np.pi))
    return x, y, k * s


def _arc_coords(k: float, x: np.ndarray, y: np.ndarray):
    """Inverse of the arc (k != 0): (x, y) -> (arclength of the foot point, signed lateral offset)."""
    phi = np.arctan2(k * x, 1.0 - k * y)  # angle about the circle centre (0, 1/k), heading of the foot point
    s = phi / k
    cx, cy, h = _arc(k, s)
    l = -(x - cx) * np.sin(h) + (y - cy) * np.cos(h)
    return s, l


# ----------------------------------------------------------------------------------------- trajectory
class EgoPoseInTime:
    """World poses of an ego motion from its road-frame pose: subclasses give `T_road_ego(t)` (4, 4),
    `T_world_road` (4, 4) and `base_timestamp_ns`."""

    def T_world_ego(self, t: float) -> np.ndarray:
        """Ego pose (4, 4, world <- ego) at t seconds after `base_timestamp_ns`."""
        return self.T_world_road @ self.T_road_ego(t)

    def time_s(self, timestamp_ns: int) -> float:
        return (int(timestamp_ns) - self.base_timestamp_ns) / 1e9

    def T_world_ego_at_ns(self, timestamp_ns: int) -> np.ndarray:
        return self.T_world_ego(self.time_s(timestamp_ns))


@dataclass(frozen=True, eq=False)
class Trajectory(EgoPoseInTime):
    """The ego's analytic motion along the road (see the module docstring)."""

    road: Road
    speed: float  # m/s of arclength along the centreline
    lateral: float  # ego offset from the centreline (m, + left)
    s0: float = 0.0
    T_world_road: np.ndarray = field(default_factory=lambda: np.eye(4))
    base_timestamp_ns: int = BASE_TIMESTAMP_NS

    def s_at(self, t: float) -> float:
        return self.s0 + self.speed * float(t)

    def T_road_ego(self, t: float) -> np.ndarray:
        x, y, h = self.road.point(self.s_at(t), self.lateral)
        return make_T(_Rz(float(h)), [float(x), float(y), 0.0])


# -------------------------------------------------------------------------------------------- objects
@dataclass(frozen=True, eq=False)
class Box:
    """A textured box standing on the ground.

    center: road-frame centre (x, y, z) with z = height / 2; size: (length along local x, width along
    local y, height); yaw: heading of local x about road +z. kind selects the texture ("building",
    "car", "pole"); color: main RGB in [0, 1]; tex: texture parameters; tex_seed: hash seed.
    """

    kind: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    color: tuple[float, float, float]
    tex: dict = field(default_factory=dict)
    tex_seed: int = 0

    @property
    def R(self) -> np.ndarray:
        """road <- box-local rotation."""
        return _Rz(self.yaw)

    @cached_property
    def _corners(self) -> np.ndarray:
        h = np.asarray(self.size) / 2.0
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return (signs * h) @ self.R.T + np.asarray(self.center)

    def corners(self) -> np.ndarray:
        """(8, 3) road-frame corners."""
        return self._corners


@dataclass(frozen=True, eq=False)
class Mover:
    """A car driving along a lane: arclength s(t) = s0 + speed * t at lateral offset l; `direction` +1
    drives towards +s, -1 towards -s (then speed < 0 and its heading is turned by pi)."""

    box: Box
    s0: float
    lateral: float
    speed: float

    def box_at(self, road: Road, t: float) -> Box:
        s = self.s0 + self.speed * float(t)
        x, y, h = road.point(s, self.lateral)
        yaw = float(h) + (np.pi if self.speed < 0 else 0.0)
        return Box(self.box.kind, (float(x), float(y), self.box.size[2] / 2.0), self.box.size, yaw,
                   self.box.color, self.box.tex, self.box.tex_seed)


# ----------------------------------------------------------------------------------------------- scene
@dataclass(frozen=True, eq=False)
class SceneSpec:
    seed: int
    name: str
    road: Road
    trajectory: Trajectory
    boxes: tuple[Box, ...] = ()
    movers: tuple[Mover, ...] = ()
    # appearance
    asphalt: tuple[float, float, float] = (0.30, 0.30, 0.32)
    verge: tuple[float, float, float] = (0.36, 0.42, 0.24)
    verge2: tuple[float, float, float] = (0.45, 0.40, 0.30)
    sidewalk: tuple[float, float, float] = (0.60, 0.58, 0.55)
    curb_paint: bool = False
    sky_horizon: tuple[float, float, float] = (0.80, 0.85, 0.90)
    sky_zenith: tuple[float, float, float] = (0.30, 0.50, 0.85)
    cloudiness: float = 0.5
    sun_dir: tuple[float, float, float] = (0.5, 0.3, 0.81)  # road frame, unit, pointing to the sun
    fog_distance: float = 700.0
    far_distance: float = 400.0  # ground farther than this is drawn as sky (no depth)
    box_cull_distance: float | None = None  # boxes whose nearest corner is farther (camera z, m) are not drawn
    tex_seed: int = 0
    description: str = ""

    @property
    def base_timestamp_ns(self) -> int:
        return self.trajectory.base_timestamp_ns

    def frame_timestamp_ns(self, k: int) -> int:
        return self.base_timestamp_ns + int(k) * FRAME_PERIOD_NS

    def time_s(self, timestamp_ns: int) -> float:
        return self.trajectory.time_s(timestamp_ns)

    def T_world_ego(self, t: float) -> np.ndarray:
        return self.trajectory.T_world_ego(t)

    def boxes_at(self, t: float) -> list[Box]:
        return list(self.boxes) + [m.box_at(self.road, t) for m in self.movers]

    def with_objects(self, boxes=(), movers=()) -> "SceneSpec":
        """The same road, ego and look with other objects (tests use an empty scene or a single box)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d.update(boxes=tuple(boxes), movers=tuple(movers))
        return SceneSpec(**d)


WALL_COLORS = (
    (0.78, 0.72, 0.62), (0.70, 0.42, 0.32), (0.85, 0.82, 0.76), (0.55, 0.55, 0.58), (0.62, 0.52, 0.42),
    (0.80, 0.66, 0.48), (0.45, 0.50, 0.56), (0.72, 0.74, 0.70), (0.58, 0.36, 0.30), (0.88, 0.78, 0.60),
    (0.40, 0.38, 0.36), (0.66, 0.70, 0.78),
)
CAR_COLORS = (
    (0.80, 0.10, 0.10), (0.10, 0.20, 0.60), (0.90, 0.90, 0.92), (0.08, 0.08, 0.09), (0.55, 0.57, 0.60),
    (0.75, 0.75, 0.78), (0.15, 0.40, 0.20), (0.85, 0.60, 0.10), (0.30, 0.18, 0.12), (0.25, 0.45, 0.70),
)


def _jitter(rng, color, amount=0.06):
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0.02, 0.98)) for c in color)


def _car_box(rng, kind_seed: int) -> Box:
    L, W, H = rng.uniform(4.0, 4.9), rng.uniform(1.72, 1.92), rng.uniform(1.40, 1.62)
    color = _jitter(rng, CAR_COLORS[int(rng.integers(len(CAR_COLORS)))], 0.04)
    return Box("car", (0.0, 0.0, H / 2), (L, W, H), 0.0, color, {}, kind_seed)


def make_scene(seed: int, name: str | None = None, *, empty: bool = False,
               s_range: tuple[float, float] = (-160.0, 320.0)) -> SceneSpec:
    """A procedural street scene from `seed`. `empty=True` keeps the road, ego and look but no objects."""
    seed = int(seed)
    rng = np.random.default_rng([seed, 0x7217])
    name = name or f"synth-{seed:04d}"

    # road: straight or a gentle arc, 2 or 4 lanes
    if rng.random() < 0.35:
        kappa = 0.0
    else:
        kappa = float(rng.choice([-1.0, 1.0]) * rng.uniform(1 / 700, 1 / 260))
    n_lanes = int(rng.choice([2, 4]))
    road = Road(kappa=kappa, n_lanes=n_lanes, lane_width=float(rng.uniform(3.3, 3.7)),
                parking_width=float(rng.uniform(2.2, 2.6)), sidewalk_width=float(rng.uniform(2.5, 4.0)))
    ego_lane = int(rng.integers(n_lanes // 2))
    speed = float(rng.uniform(8.0, 12.0))
    yaw0 = float(rng.uniform(-np.pi, np.pi))
    offset = rng.uniform(-2000.0, 2000.0, size=2)
    T_world_road = make_T(_Rz(yaw0), [float(offset[0]), float(offset[1]), 0.0])
    traj = Trajectory(road, speed, road.lane_center(ego_lane), 0.0, T_world_road,
                      BASE_TIMESTAMP_NS + seed * 1_000_000_000_000)

    look = random_look(rng)
    desc = (f"synthetic street, seed {seed}, {n_lanes} lanes, curvature {kappa:.5f} 1/m, "
            f"ego {speed:.2f} m/s in lane {ego_lane}")
    spec = SceneSpec(seed, name, road, traj, (), (), description=desc, **look)
    if empty:
        return spec
    boxes, movers = populate_street(rng, road, s_range, ego_lane, speed)
    return spec.with_objects(boxes, movers)


def random_look(rng) -> dict:
    """The appearance fields of a SceneSpec (sky, sun, ground colours, texture seed), drawn from rng."""
    sun_az, sun_el = rng.uniform(-np.pi, np.pi), rng.uniform(np.radians(30), np.radians(65))
    return dict(
        asphalt=_jitter(rng, (0.30, 0.30, 0.32), 0.04),
        verge=_jitter(rng, [(0.36, 0.42, 0.24), (0.42, 0.40, 0.30), (0.30, 0.38, 0.22)][int(rng.integers(3))], 0.04),
        verge2=_jitter(rng, (0.46, 0.41, 0.32), 0.04),
        sidewalk=_jitter(rng, (0.60, 0.58, 0.55), 0.05),
        curb_paint=bool(rng.random() < 0.4),
        sky_horizon=_jitter(rng, (0.80, 0.85, 0.90), 0.04),
        sky_zenith=_jitter(rng, (0.30, 0.50, 0.85), 0.06),
        cloudiness=float(rng.uniform(0.2, 0.8)),
        sun_dir=(float(np.cos(sun_el) * np.cos(sun_az)), float(np.cos(sun_el) * np.sin(sun_az)), float(np.sin(sun_el))),
        fog_distance=float(rng.uniform(500.0, 900.0)),
        tex_seed=int(rng.integers(2**31)),
    )


def populate_street(rng, road: Road, s_range: tuple[float, float], ego_lane: int, ego_speed: float,
                    traffic_lanes: list[int] | None = None) -> tuple[list[Box], list[Mover]]:
    """Buildings, parked cars, lamp posts and lane traffic along `road`, drawn from rng.

    traffic_lanes: the lanes (Road.lane_center numbering) that get moving cars; None = every lane, the ego's
    at the ego speed and clear of the ego (make_scene). Planning scenes pass the lanes their ego never enters.
    """
    boxes: list[Box] = []
    s_lo, s_hi = s_range
    n_lanes = road.n_lanes
    speed = ego_speed
    # buildings on both sides
    for side in (-1.0, 1.0):
        s = s_lo + rng.uniform(0.0, 10.0)
        while s < s_hi:
            L = rng.uniform(8.0, 26.0)
            D = rng.uniform(8.0, 18.0)
            floor_h = rng.uniform(2.9, 3.6)
            floors = int(rng.integers(2, 10))
            H = floors * floor_h + rng.uniform(0.3, 1.2)
            setback = rng.uniform(0.8, 4.0)
            s_mid = s + L / 2.0
            l_mid = side * (road.sidewalk_outer + setback + D / 2.0)
            x, y, h = road.point(s_mid, l_mid)
            wall = _jitter(rng, WALL_COLORS[int(rng.integers(len(WALL_COLORS)))])
            tex = dict(
                floor_h=float(floor_h),
                win_spacing=float(rng.uniform(2.4, 4.0)),
                win_w_frac=float(rng.uniform(0.40, 0.70)),
                win_h_frac=float(rng.uniform(0.40, 0.60)),
                glass=_jitter(rng, (0.16, 0.21, 0.28), 0.05),
                lit_prob=float(rng.uniform(0.0, 0.25)),
                roof=_jitter(rng, (0.32, 0.31, 0.30), 0.06),
                shop=bool(rng.random() < 0.5),
            )
            boxes.append(Box("building", (float(x), float(y), H / 2.0), (L, D, H), float(h), wall, tex,
                             int(rng.integers(2**31))))
            s += L + (rng.uniform(1.0, 8.0) if rng.random() < 0.5 else rng.uniform(0.0, 0.6))
    # parked cars in the parking strips
    for side in (-1.0, 1.0):
        s = max(s_lo, -110.0) + rng.uniform(0.0, 6.0)
        while s < min(s_hi, 220.0):
            car = _car_box(rng, int(rng.integers(2**31)))
            if rng.random() < 0.6:
                l = side * (road.lanes_half_width + road.parking_width / 2.0 + rng.uniform(-0.15, 0.15))
                x, y, h = road.point(s + car.size[0] / 2.0, l)
                yaw = float(h) + (np.pi if side > 0 else 0.0) + rng.uniform(-0.03, 0.03)
                boxes.append(Box("car", (float(x), float(y), car.size[2] / 2.0), car.size, yaw, car.color, {},
                                 car.tex_seed))
            s += car.size[0] + rng.uniform(1.0, 7.0)
    # lamp posts on the sidewalks
    for side in (-1.0, 1.0):
        s = s_lo + rng.uniform(0.0, 30.0)
        spacing = rng.uniform(22.0, 36.0)
        while s < s_hi:
            x, y, h = road.point(s, side * (road.half_width + road.curb_width + 0.5))
            boxes.append(Box("pole", (float(x), float(y), 3.5), (0.22, 0.22, 7.0), float(h), (0.42, 0.43, 0.45), {},
                             int(rng.integers(2**31))))
            s += spacing
    # traffic: every lane gets cars at one lane speed (so cars of a lane never collide);
    # the ego's lane moves at the ego speed and keeps clear of the ego.
    movers: list[Mover] = []
    for k in list(range(n_lanes // 2)) + [-(j + 1) for j in range(n_lanes // 2)]:
        if traffic_lanes is not None and k not in traffic_lanes:
            continue
        lane_l = road.lane_center(k)
        if k == ego_lane:
            v = speed
        elif k >= 0:
            v = float(rng.uniform(7.0, 13.0))
        else:
            v = -float(rng.uniform(7.0, 13.0))
        s = -100.0 + rng.uniform(0.0, 30.0)
        while s < 220.0:
            car = _car_box(rng, int(rng.integers(2**31)))
            if not (k == ego_lane and -14.0 < s < 16.0) and rng.random() < 0.55:
                movers.append(Mover(car, float(s), float(lane_l + rng.uniform(-0.2, 0.2)), v))
            s += rng.uniform(14.0, 45.0)
    return boxes, movers
