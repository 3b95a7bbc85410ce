"""Planning scenarios: road geometry by hand, scenario behaviour (the past hides what the future does, every
manoeuvre starts after the last anchor, the true futures are collision-free), labels, per-frame poses and
objects, anchor-only rendering, determinism, and that the images show the cue (brake lights)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tritool.synthetic import FRONT_CAMERAS, Road, camera_spec, render_camera
from tritool.synthetic.planning import (PlanningDataConfig, anchor_trajectory, read_scenarios, scene_record,
                                             write_planning_data)
from tritool.synthetic.scenarios import (EGO_FOOTPRINT, EGO_FRONT_M, PLANNING_SCENARIOS, ProfileMover,
                                              anchor_frames, anchor_window, make_planning_scene, scenario_of)
from tritool.policy.metrics import swept_collisions
from tritool.tokens.trajectory import sample_trajectory
from tritool.errors import TritoolError
from tritool.geometry.se3 import invert_T, yaw_of


# ------------------------------------------------------------------------------------------ road
@pytest.mark.parametrize("kappa, start, s, l, want_xy, want_h", [
    # straight part: (s, l)
    (1 / 50, 20.0, 10.0, -2.0, (10.0, -2.0), 0.0),
    # a quarter of the left arc of radius 50 from (20, 0): centre (20, 50) -> (70, 50), heading pi/2; right
    # of the centreline (l = -2) is the +x side there
    (1 / 50, 20.0, 20.0 + 50 * math.pi / 2, -2.0, (72.0, 50.0), math.pi / 2),
    # a quarter of the right arc of radius 40 from (5, 0): centre (5, -40) -> (45, -40), heading -pi/2; left = +x
    (-1 / 40, 5.0, 5.0 + 40 * math.pi / 2, 1.0, (46.0, -40.0), -math.pi / 2),
])
def test_road_straight_then_arc_by_hand(kappa, start, s, l, want_xy, want_h):
    road = Road(kappa=kappa, curve_start=start)
    x, y, h = road.point(s, l)
    np.testing.assert_allclose([x, y], want_xy, atol=1e-9)
    assert float(h) == pytest.approx(want_h, abs=1e-12)
    assert float(road.heading(s)) == pytest.approx(want_h, abs=1e-12)
    s2, l2 = road.to_road_coords(np.array(x), np.array(y))
    assert float(s2) == pytest.approx(s, abs=1e-9) and float(l2) == pytest.approx(l, abs=1e-9)


def test_road_without_curve_start_is_the_old_arc():
    a, b = Road(kappa=1 / 300), Road(kappa=1 / 300, curve_start=None)
    s = np.linspace(-50, 200, 7)
    for u, v in zip(a.centreline(s), b.centreline(s)):
        np.testing.assert_array_equal(u, v)
    np.testing.assert_array_equal(a.heading(s), (1 / 300) * s)  # the very kappa * s the renderer used before


# ------------------------------------------------------------------------------------------ scenarios
def _relative(spec, frame: int):
    """Trajectory at the anchor frame, as the benchmark samples it (10 Hz frame poses, ego frame at t0)."""
    n = 71
    ts = np.array([spec.frame_timestamp_ns(k) for k in range(n)], dtype=np.int64)
    poses = np.stack([spec.trajectory.T_world_ego_at_ns(t) for t in ts])
    return sample_trajectory(ts, poses, int(ts[frame]), 10, 50)


@pytest.mark.parametrize("scenario, sign", [("curve_left", 1.0), ("curve_right", -1.0)])
def test_curve_future_turns_while_the_past_is_straight(scenario, sign):
    spec, info = make_planning_scene(0, 1, scenario)
    road, traj = spec.road, spec.trajectory
    for a in info["anchor_frames"]:
        tr = _relative(spec, a)
        assert tr["valid"].all()
        past_yaw, past_y = tr["yaw"][:11], tr["xy"][:11, 1]
        assert np.abs(past_yaw).max() < 1e-9 and np.abs(past_y).max() < 1e-6  # straight, in the ego's own line
        assert sign * tr["yaw"][-1] > 0.15  # ~9 degrees or more of turn within 5 s
        ahead = road.curve_start - traj.s_at(a * 0.1)
        assert 1.0 <= ahead <= 30.0  # still ahead at every anchor
    assert 18.0 <= road.curve_start - traj.s_at(info["anchor_frames"][0] * 0.1) <= 30.0
    # the road drives the ego: it stays on its lane centre through the bend, heading along the road
    l0 = road.lane_center(info["ego_lane"])
    for t in np.linspace(0.0, 6.5, 27):
        T = traj.T_road_ego(t)
        s, l = road.to_road_coords(np.array(T[0, 3]), np.array(T[1, 3]))
        assert float(l) == pytest.approx(l0, abs=1e-6) and float(s) == pytest.approx(traj.s_at(t), abs=1e-6)
        assert yaw_of(T) == pytest.approx(float(road.heading(traj.s_at(t))), abs=1e-6)


def test_lead_brake_ego_slows_behind_the_lead_car():
    spec, info = make_planning_scene(0, 3, "lead_brake")
    p = info["params"]
    traj = spec.trajectory
    lead = next(m for m in spec.movers if isinstance(m, ProfileMover))
    v = info["ego_speed_mps"]
    first, last = info["anchor_frames"][0] * 0.1, info["anchor_frames"][-1] * 0.1
    assert p["lead_brake_t_s"] < first and last < p["ego_brake_t_s"]  # lights on at every t0; the ego brakes later
    tr = _relative(spec, info["anchor_frames"][0])
    past_speed = np.linalg.norm(np.diff(tr["xy"][:11], axis=0), axis=1) / 0.1
    np.testing.assert_allclose(past_speed, v, rtol=1e-6)
    fut_speed = np.linalg.norm(np.diff(tr["xy"][10:], axis=0), axis=1) / 0.1
    assert fut_speed[-1] < 0.05 and fut_speed.min() < v - 5  # the ego decelerates to a stop
    assert np.all(np.diff(fut_speed) < 1e-6)  # and only decelerates
    for t in np.linspace(0.0, 7.0, 71):  # never closer than 1.5 m bumper to bumper
        gap = lead.s_at(t) - traj.s_at(t) - EGO_FRONT_M - lead.box.size[0] / 2
        assert gap >= 1.5 - 1e-9
        assert lead.box_at(spec.road, t).tex["brake"] == (t >= p["lead_brake_t_s"])
    # both come to rest: the ego at the clearance it was given behind the lead car
    t_r, a_e = p["ego_brake_t_s"], p["ego_decel_mps2"]
    ego_stop = traj.s_at(t_r) + v * v / (2 * a_e)
    lead_stop = lead.s_at(p["lead_brake_t_s"]) + v * v / (2 * p["lead_decel_mps2"])
    assert lead_stop - ego_stop - EGO_FRONT_M - lead.box.size[0] / 2 == pytest.approx(p["stop_clearance_m"], abs=0.02)
    t_end = t_r + v / a_e
    if t_end < 7.9:  # inside the tabulated profile
        assert traj.s_at(t_end + 0.05) == pytest.approx(ego_stop, abs=0.02) and traj.speed_at(t_end + 0.05) < 1e-6


def test_obstacle_ego_stops_or_changes_lane_before_the_barrier():
    kinds = {}
    for i in range(4, 60, 5):  # the obstacle scenes of a set; 2-lane roads stop, 4-lane roads change lane
        spec, info = make_planning_scene(0, i, "obstacle")
        kinds.setdefault(info["params"]["maneuver"], (spec, info))
        if len(kinds) == 2:
            break
    assert set(kinds) == {"stop", "lane_change"}
    for maneuver, (spec, info) in kinds.items():
        p, traj = info["params"], spec.trajectory
        barrier = next(b for b in spec.boxes if b.kind == "barrier")
        l0 = spec.road.lane_center(info["ego_lane"])
        assert float(spec.road.to_road_coords(np.array(barrier.center[0]), np.array(barrier.center[1]))[1]) == \
            pytest.approx(l0, abs=1e-9)
        tr = _relative(spec, info["anchor_frames"][0])
        assert np.abs(tr["yaw"][:11]).max() < 1e-9 and np.abs(tr["xy"][:11, 1]).max() < 1e-6
        if maneuver == "stop":  # the ego brakes at a constant rate to rest the given clearance before the barrier
            face = p["barrier_s"] - barrier.size[0] / 2
            v, t_m, a_e = info["ego_speed_mps"], p["ego_brake_t_s"], p["ego_decel_mps2"]
            assert face - traj.s_at(t_m) == pytest.approx(p["act_distance_m"] - barrier.size[0] / 2, abs=1e-6)
            assert face - (traj.s_at(t_m) + v * v / (2 * a_e) + EGO_FRONT_M) == pytest.approx(p["stop_clearance_m"],
                                                                                               abs=1e-6)
            assert traj.speed_at(t_m + 1.0) == pytest.approx(v - a_e, abs=0.01)
        else:
            assert traj.lateral_at(0.0) == l0
            assert traj.lateral_at(6.5) == pytest.approx(p["target_lateral_m"], abs=1e-9)
            assert abs(tr["xy"][-1, 1]) > 3.0  # one lane width sideways within 5 s


def test_every_maneuver_starts_after_the_last_anchor_and_the_truth_never_collides():
    """50 scenes: at every anchor the past second is plain constant-speed driving (the manoeuvre starts after
    the last t0) and the true 5 s future's swept footprint clears the lead car and the barrier."""
    t_first, t_last = anchor_window(71)
    assert (t_first, t_last) == (1.0, 2.0)
    started = []
    for i in range(50):
        spec, info = make_planning_scene(0, i, scenario_of(i))
        start = info["params"]["maneuver_start_s"]
        if info["scenario"] == "cruise":
            assert start is None
            continue
        started.append(start)
        assert start > t_last + 0.05 and start < t_first + 5.0  # after every anchor, inside the first one's 5 s
        rec = {"name": spec.name, **scene_record(spec, info, 71)}
        assert len(rec["objects"]) == {"curve_left": 0, "curve_right": 0, "lead_brake": 1, "obstacle": 1}[info["scenario"]]
        for a in (10, 15, 20):
            tr = anchor_trajectory(rec, a)
            speed = np.linalg.norm(np.diff(tr["xy"][:11], axis=0), axis=1) / 0.1
            np.testing.assert_allclose(speed, info["ego_speed_mps"], rtol=1e-6)
            assert np.abs(tr["yaw"][:11]).max() < 1e-9
            if len(tr["objects"]):
                hit = swept_collisions(tr["xy"][None, 11:], tr["objects"][None], tr["objects_valid"][None], EGO_FOOTPRINT)
                assert hit.tolist() == [0], (spec.name, a)
    assert len(started) == 40


def test_scene_record_objects_by_hand():
    """The lead car's recorded world pose is its road-frame box through T_world_road; in the ego frame at t0
    (anchor_trajectory) it sits gap + v t0 - (ego s at t0) ahead, on the ego's line."""
    spec, info = make_planning_scene(0, 3, "lead_brake")
    rec = {"name": spec.name, **scene_record(spec, info, 71)}
    lead = next(m for m in spec.movers if isinstance(m, ProfileMover))
    (obj,) = rec["objects"]
    assert obj["role"] == "lead" and obj["kind"] == "car" and obj["size"] == list(lead.box.size)
    T = np.asarray(rec["frames"]["T_world_ego"][10]).reshape(4, 4)
    np.testing.assert_allclose(T, spec.trajectory.T_world_ego_at_ns(rec["frames"]["timestamp_ns"][10]))
    tr = anchor_trajectory(rec, 10)
    ahead = lead.s_at(1.0) - spec.trajectory.s_at(1.0)
    np.testing.assert_allclose(tr["objects"][0, 0, :3], [ahead, 0.0, 0.0], atol=1e-6)
    ahead_1s = lead.s_at(2.0) - spec.trajectory.s_at(1.0)
    np.testing.assert_allclose(tr["objects"][0, 10, :2], [ahead_1s, 0.0], atol=1e-6)


def test_cruise_is_plain_constant_speed():
    spec, info = make_planning_scene(0, 0, "cruise")
    assert all(isinstance(m, ProfileMover) for m in spec.movers)  # no traffic but the scenario's own lead car
    busy, _ = make_planning_scene(0, 0, "cruise", traffic=True)
    assert len(busy.movers) > len(spec.movers)
    tr = _relative(spec, info["anchor_frames"][0])
    speed = np.linalg.norm(np.diff(tr["xy"], axis=0), axis=1) / 0.1
    np.testing.assert_allclose(speed, info["ego_speed_mps"] * speed / speed, rtol=2e-3)  # off-centre on an arc: 1 - kappa l


def test_scenarios_are_deterministic_by_seed():
    a, ia = make_planning_scene(5, 3, "lead_brake")
    b, ib = make_planning_scene(5, 3, "lead_brake")
    c, ic = make_planning_scene(6, 3, "lead_brake")
    assert ia == ib and ia != ic
    np.testing.assert_array_equal(a.trajectory.s, b.trajectory.s)
    assert [x.center for x in a.boxes] == [x.center for x in b.boxes]
    assert [x.center for x in a.boxes] != [x.center for x in c.boxes]
    assert [scenario_of(i) for i in range(7)] == list(PLANNING_SCENARIOS) + ["cruise", "curve_left"]
    assert anchor_frames(71) == list(range(10, 21)) and anchor_frames(61) == [10]
    with pytest.raises(TritoolError):
        make_planning_scene(0, 0, "cruise", n_frames=60)


def test_brake_lights_show_in_the_tele_camera():
    spec, info = make_planning_scene(0, 3, "lead_brake")
    lead = next(m for m in spec.movers if isinstance(m, ProfileMover))
    only = spec.with_objects([], [lead])
    cam = camera_spec("CAM_FRONT_TELE")
    t_b = info["params"]["lead_brake_t_s"]

    def glowing(t):  # lit brake-light pixels: R >= 240 with little green, out of reach of any shaded paint
        rgb = render_camera(only, cam, only.base_timestamp_ns + int(round(t * 1e9)), (64, 96))[0].astype(int)
        return int(((rgb[..., 0] >= 240) & (rgb[..., 1] < 80)).sum())

    assert t_b < 1.0 and glowing(t_b - 0.05) == 0 and glowing(1.0) >= 5  # lit at the first anchor, 14-26 m ahead


def test_planning_set_is_byte_identical_and_labelled(tmp_path):
    cfg = PlanningDataConfig(scenes=2, seed=3, frames=61, image_hw=(16, 24), cameras=("CAM_FRONT_WIDE",))
    anchors_only = write_planning_data(tmp_path / "c", PlanningDataConfig(
        scenes=2, seed=3, frames=71, image_hw=(16, 24), cameras=("CAM_FRONT_WIDE",), anchor_stride=5,
        render="anchors"), workers=1)
    assert anchors_only["images"] == 2 * 3 and anchors_only["frames"] == 2 * 71  # 3 anchors imaged, 71 poses
    doc_c = read_scenarios(tmp_path / "c")
    assert [s["anchor_frames"] for s in doc_c["scenes"]] == [[10, 15, 20]] * 2
    assert all(len(s["frames"]["T_world_ego"]) == 71 and s["rendered_frames"] == [10, 15, 20] for s in doc_c["scenes"])
    assert len(list((tmp_path / "c" / "nuscenes" / "samples" / "CAM_FRONT_WIDE").iterdir())) == 6

    def tree(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    s1 = write_planning_data(tmp_path / "a", cfg, workers=1)
    write_planning_data(tmp_path / "b", cfg, workers=1)
    assert tree(tmp_path / "a") == tree(tmp_path / "b")
    assert s1["images"] == 2 * 61 and s1["scenario_counts"]["cruise"] == 1 and s1["scenario_counts"]["curve_left"] == 1
    doc = read_scenarios(tmp_path / "a")
    assert [(s["name"], s["scenario"]) for s in doc["scenes"]] == [("plan-0000", "cruise"), ("plan-0001", "curve_left")]
    assert doc["config"]["seed"] == 3 and doc["scenes"][1]["anchor_frames"] == [10]
    scene_table = json.loads((tmp_path / "a" / "nuscenes" / "v1.0-synthetic" / "scene.json").read_text())
    assert [t["description"].split("planning scenario ")[1] for t in scene_table] == ["cruise", "curve_left"]
    write_planning_data(tmp_path / "a", PlanningDataConfig(scenes=1, seed=4, frames=61, image_hw=(16, 24),
                                                           cameras=("CAM_FRONT_WIDE",)), workers=1)
    assert [s["name"] for s in read_scenarios(tmp_path / "a")["scenes"]] == ["plan-0000"]  # replaced, not mixed
    assert len(list((tmp_path / "a" / "nuscenes" / "samples" / "CAM_FRONT_WIDE").iterdir())) == 61
    with pytest.raises(TritoolError):
        PlanningDataConfig(frames=60).check()
    (tmp_path / "a" / "scenarios.json").write_text("{}")
    with pytest.raises(TritoolError, match="scenarios.json"):
        read_scenarios(tmp_path / "a")


def test_front_cameras_are_the_default_planning_rig():
    assert PlanningDataConfig().cameras == FRONT_CAMERAS
