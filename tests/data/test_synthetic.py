"""The synthetic sample rig: geometry checked against hand-computed values, nuScenes round trip, determinism."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tritool.data.images import decode_depth, decode_rgb
from tritool.synthetic import (
    CAMERA_NAMES,
    FRONT_CAMERAS,
    REAR_CAMERAS,
    RIG,
    SAMPLE_SCENES,
    Box,
    Road,
    Trajectory,
    camera_spec,
    generate_scene,
    make_scene,
    render_camera,
    street_scenes,
    write_nuscenes,
    write_sample_data,
)
from tritool.errors import TritoolError
from tritool.geometry.camera import fov_deg, project, resize_intrinsics, unproject
from tritool.geometry.se3 import invert_T, is_rigid, make_T, yaw_of

SMALL = (24, 40)


def _quat_wxyz_to_R_by_hand(q):
    """Independent of tritool.geometry.se3: the textbook Hamilton (w, x, y, z) rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ])


# ----------------------------------------------------------------------------------------------- rig
def test_rig_names_and_facing():
    assert CAMERA_NAMES == ("CAM_FRONT_WIDE", "CAM_FRONT_TELE", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT",
                            "CAM_REAR", "CAM_REAR_LEFT", "CAM_REAR_RIGHT")
    assert len(FRONT_CAMERAS) == 4 and len(REAR_CAMERAS) == 3


def test_optical_axes_point_where_the_names_say():
    for cam in RIG:
        T = cam.T_ego_cam
        assert is_rigid(T, 1e-12)
        axis, down = T[:3, 2], T[:3, 1]
        n = cam.name
        if n.startswith("CAM_FRONT"):
            assert axis[0] > 0.3, n
        if n.startswith("CAM_REAR"):
            assert axis[0] < -0.3, n
        if n.endswith("LEFT"):
            assert axis[1] > 0.3, n
        elif n.endswith("RIGHT"):
            assert axis[1] < -0.3, n
        else:
            assert abs(axis[1]) < 0.05, n
        assert down[2] < -0.9, n  # image rows run downwards: cameras are upright
        assert 0.5 < T[2, 3] < 2.5  # mounted above the ground, ego origin on the ground
        # x_right = y_down x z_forward... i.e. a right-handed OpenCV frame: x cross y = z
        np.testing.assert_allclose(np.cross(T[:3, 0], T[:3, 1]), T[:3, 2], atol=1e-12)
    # right camera of the front: image x points to ego -y
    assert camera_spec("CAM_FRONT_WIDE").T_ego_cam[1, 0] < -0.99


def test_fields_of_view_and_intrinsics_scale_with_pixel_centres():
    hw = (160, 256)
    h_wide, _ = fov_deg(camera_spec("CAM_FRONT_WIDE").K(hw), hw[1], hw[0])
    h_tele, _ = fov_deg(camera_spec("CAM_FRONT_TELE").K(hw), hw[1], hw[0])
    assert 115 < h_wide < 125 and 30 < h_tele < 50
    K = camera_spec("CAM_FRONT_WIDE").K(hw)
    assert K[0, 2] == 127.5 and K[1, 2] == 79.5  # image centre with integer pixel centres
    for cam in RIG:
        np.testing.assert_allclose(cam.K((320, 512)), resize_intrinsics(cam.K(hw), hw, (320, 512)), atol=1e-9)


# -------------------------------------------------------------------------------------- ground depth
@pytest.mark.parametrize("name,u,v", [("CAM_FRONT_WIDE", 100, 120), ("CAM_FRONT_WIDE", 200, 150), ("CAM_REAR", 60, 130)])
def test_ground_ray_depth_by_hand(name, u, v):
    spec = make_scene(5, empty=True)
    cam = camera_spec(name)
    assert cam.roll_deg == 0.0  # the hand formula below assumes no roll
    hw = (160, 256)
    ts = spec.frame_timestamp_ns(3) + cam.time_offset_ns
    _, depth, K, _ = render_camera(spec, cam, ts, hw)
    # camera at height h pitched down by theta: the ray (xn, yn, 1) falls by sin(theta) + cos(theta) yn
    # per unit of camera z, so it meets the ground at camera z = h / (sin(theta) + cos(theta) yn)
    h, th = cam.position[2], math.radians(cam.pitch_deg)
    cy = (hw[0] - 1) / 2 + cam.principal_offset[1] * hw[0]
    fy = (hw[1] / 2) / math.tan(math.radians(cam.hfov_deg) / 2)
    yn = (v - cy) / fy
    expected = h / (math.sin(th) + math.cos(th) * yn)
    assert depth[v, u] == pytest.approx(expected, abs=1e-4)
    # unprojecting (u, v, depth) lands on the ground plane z = 0 of the ego frame
    p = unproject(K, cam.T_ego_cam, np.array([u, v], dtype=np.float64), np.float64(depth[v, u]))
    assert abs(p[2]) < 1e-4
    # the whole image: every pixel with depth is on the ground; rows above the horizon are sky (0)
    vv, uu = np.nonzero(depth > 0)
    pts = unproject(K, cam.T_ego_cam, np.stack([uu, vv], -1).astype(np.float64), depth[vv, uu].astype(np.float64))
    assert np.abs(pts[:, 2]).max() < 1e-3
    v_horizon = cy - fy * math.tan(th)
    assert (depth[: int(math.floor(v_horizon)) - 1] == 0).all()


def test_depth_png_matches_render():
    spec = make_scene(5, empty=True)
    f = generate_scene(5, n_frames=1, image_hw=(160, 256), cameras=["CAM_FRONT_WIDE"], spec=spec)[0]
    c = f.cameras[0]
    d_png = decode_depth(c.depth_bytes, c.depth_scale)
    _, d, _, _ = render_camera(spec, camera_spec("CAM_FRONT_WIDE"), c.timestamp_ns, (160, 256))
    assert c.depth_scale == 0.01
    assert ((d_png > 0) == (d > 0)).all()
    assert np.abs(d_png - d).max() <= 0.005 + 1e-5


# ----------------------------------------------------------------------------------------- box edge
def test_box_corner_projects_where_the_depth_jumps():
    base = make_scene(7, empty=True)
    cam = camera_spec("CAM_FRONT_WIDE")
    hw = (160, 256)
    ts = base.frame_timestamp_ns(2)
    t = base.time_s(ts)
    T_road_ego = base.trajectory.T_road_ego(t)
    # a red box in the ego frame: near face at x = 19, spanning y in [-1, 3], z in [0, 3]
    c_ego = np.array([20.0, 1.0, 1.5])
    c_road = T_road_ego[:3, :3] @ c_ego + T_road_ego[:3, 3]
    box = Box("pole", tuple(c_road), (2.0, 4.0, 3.0), yaw_of(T_road_ego), (0.9, 0.08, 0.08))
    spec = base.with_objects([box])
    rgb, depth, K, _ = render_camera(spec, cam, ts, hw)
    T = cam.T_ego_cam

    def on_face(v, u):
        if depth[v, u] <= 0:
            return False
        p = unproject(K, T, np.array([u, v], dtype=np.float64), np.float64(depth[v, u]))
        return abs(p[0] - 19.0) < 1e-3 and -1 <= p[1] <= 3 and 0 <= p[2] <= 3

    corner_uv, corner_z, front = project(K, T, np.array([19.0, 3.0, 3.0]))
    assert front
    # left edge (19, 3, z): first face pixel of a row is the first pixel centre right of the projected edge
    e0, _, _ = project(K, T, np.array([19.0, 3.0, 0.0]))
    r = int(round(corner_uv[1])) + 4
    u_edge = e0[0] + (corner_uv[0] - e0[0]) * (r - e0[1]) / (corner_uv[1] - e0[1])
    cols = [u for u in range(hw[1]) if on_face(r, u)]
    assert cols and cols[0] == math.ceil(u_edge)
    # top edge (19, y, 3): first face pixel of a column is the first pixel centre below the projected edge
    e1, _, _ = project(K, T, np.array([19.0, -1.0, 3.0]))
    c = int(round(corner_uv[0])) + 4
    v_edge = corner_uv[1] + (e1[1] - corner_uv[1]) * (c - corner_uv[0]) / (e1[0] - corner_uv[0])
    rows = [v for v in range(hw[0]) if on_face(v, c)]
    assert rows and rows[0] == math.ceil(v_edge)
    # the colour changes across the corner too: red inside, not red outside
    ui, vi = math.ceil(corner_uv[0]) + 1, math.ceil(corner_uv[1]) + 1
    uo, vo = math.floor(corner_uv[0]) - 1, math.floor(corner_uv[1]) - 1
    assert rgb[vi, ui, 0] > 120 and rgb[vi, ui, 1] < 60
    assert not (rgb[vo, uo, 0] > 120 and rgb[vo, uo, 1] < 60)
    assert depth[vo, uo] == 0  # sky above-left of the top corner (the box top is above the horizon)
    # face depth is the camera z of the plane x = 19 at that pixel
    assert on_face(vi, ui)


# --------------------------------------------------------------------------------------- trajectory
def _road_point_by_hand(kappa, s, l):
    if kappa == 0:
        return np.array([s, l]), 0.0
    return np.array([math.sin(kappa * s) / kappa - l * math.sin(kappa * s),
                     (1 - math.cos(kappa * s)) / kappa + l * math.cos(kappa * s)]), kappa * s


@pytest.mark.parametrize("kappa", [0.0, 1 / 300, -1 / 450])
def test_trajectory_is_the_analytic_arc(kappa):
    T_wr = make_T(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), [100.0, -50.0, 0.0])
    traj = Trajectory(Road(kappa=kappa), speed=10.0, lateral=-1.75, s0=3.0, T_world_road=T_wr)
    for t in (0.0, 0.105, 1.5, 4.0):
        T = traj.T_world_ego(t)
        assert is_rigid(T, 1e-12)
        xy, heading = _road_point_by_hand(kappa, 3.0 + 10.0 * t, -1.75)
        T_re = invert_T(T_wr) @ T
        np.testing.assert_allclose(T_re[:2, 3], xy, atol=1e-9)
        assert T_re[2, 3] == 0.0
        assert yaw_of(T_re) == pytest.approx(heading, abs=1e-12)


def test_frames_follow_the_trajectory_with_per_camera_poses():
    spec = make_scene(0)
    frames = generate_scene(0, n_frames=3, image_hw=SMALL)
    traj = spec.trajectory
    assert [f.frame_index for f in frames] == [0, 1, 2]
    for k, f in enumerate(frames):
        assert f.timestamp_ns == spec.base_timestamp_ns + k * 100_000_000
        np.testing.assert_allclose(f.T_world_ego, traj.T_world_ego(k * 0.1), atol=1e-9)
        assert [c.name for c in f.cameras] == list(CAMERA_NAMES)
        for i, c in enumerate(f.cameras):
            assert c.timestamp_ns == f.timestamp_ns + i * 5_000_000
            assert c.timestamp_ns % 1000 == 0
            np.testing.assert_allclose(c.T_world_ego, traj.T_world_ego(k * 0.1 + i * 0.005), atol=1e-9)
            np.testing.assert_allclose(c.T_ego_cam, camera_spec(c.name).T_ego_cam, atol=0)
            assert (c.height, c.width) == SMALL and c.image_format == "jpeg"
            assert decode_rgb(c.image_bytes, "jpeg").shape == (*SMALL, 3)
    # the ego moves 8-12 m/s: 10 Hz frames are 0.8-1.2 m apart (times (1 - kappa l) off the centreline)
    step = np.linalg.norm(frames[1].T_world_ego[:3, 3] - frames[0].T_world_ego[:3, 3])
    assert 0.75 < step < 1.25
    # the camera fired 30 ms after CAM_FRONT_WIDE sits 30 ms further along
    gap = np.linalg.norm(frames[0].cameras[-1].T_world_ego[:3, 3] - frames[0].cameras[0].T_world_ego[:3, 3])
    assert gap == pytest.approx(step * 0.3, rel=1e-3)


def test_seeds_give_different_scenes_of_one_style():
    a, b = make_scene(0), make_scene(2)
    assert len(a.boxes) > 50 and len(b.boxes) > 50 and a.movers and b.movers
    assert {x.kind for x in a.boxes} == {"building", "car", "pole"}
    ca = sorted(round(x.center[0], 3) for x in a.boxes if x.kind == "building")
    cb = sorted(round(x.center[0], 3) for x in b.boxes if x.kind == "building")
    assert ca != cb
    # no object stands on the ego's path: the ego lane is clear for +-14 m around the start
    road = a.road
    for box in a.boxes_at(0.0):
        s, l = road.to_road_coords(np.array(box.center[0]), np.array(box.center[1]))
        if abs(l - a.trajectory.lateral) < 1.8:
            assert not (-14 < s < 16), box


# --------------------------------------------------------------------------------- nuScenes writer
def _read_tables(root: Path, version: str) -> dict[str, list[dict]]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((root / version).glob("*.json"))}


@pytest.fixture(scope="module")
def small_scenes():
    return {
        "synth-a": generate_scene(0, "synth-a", n_frames=2, image_hw=SMALL),
        "synth-b": generate_scene(1, "synth-b", n_frames=3, image_hw=SMALL),
    }


def test_nuscenes_round_trip_by_hand(small_scenes, tmp_path):
    info = write_nuscenes(small_scenes, tmp_path, version="v1.0-synthetic")
    assert info["images"] == 5 * 7 and info["samples"] == 5 and info["scenes"] == 2
    t = _read_tables(tmp_path, "v1.0-synthetic")
    for name in ("attribute", "category", "instance", "sample_annotation", "visibility", "map"):
        assert t[name] == []
    by = {name: {r["token"]: r for r in rows} for name, rows in t.items()}
    assert len(t["sensor"]) == 7 and all(r["modality"] == "camera" for r in t["sensor"])
    assert len(t["calibrated_sensor"]) == 14 and len(t["log"]) == 2
    frames = {(f.scene, c.name, c.timestamp_ns): (f, c) for fs in small_scenes.values() for f in fs for c in f.cameras}
    assert len(t["sample_data"]) == len(frames) == len(t["ego_pose"])
    seen = set()
    for sd in t["sample_data"]:
        cs = by["calibrated_sensor"][sd["calibrated_sensor_token"]]
        sensor = by["sensor"][cs["sensor_token"]]
        sample = by["sample"][sd["sample_token"]]
        scene = by["scene"][sample["scene_token"]]
        f, c = frames[(scene["name"], sensor["channel"], sd["timestamp"] * 1000)]
        seen.add((scene["name"], sensor["channel"], sd["timestamp"]))
        assert sd["timestamp"] * 1000 == c.timestamp_ns
        assert sample["timestamp"] * 1000 == f.timestamp_ns
        # ego <- camera from translation + (w, x, y, z)
        T = np.eye(4)
        T[:3, :3] = _quat_wxyz_to_R_by_hand(cs["rotation"])
        T[:3, 3] = cs["translation"]
        np.testing.assert_allclose(T, c.T_ego_cam, atol=1e-9)
        np.testing.assert_allclose(np.array(cs["camera_intrinsic"]), c.K, atol=1e-12)
        pose = by["ego_pose"][sd["ego_pose_token"]]
        assert pose["timestamp"] == sd["timestamp"]
        Tw = np.eye(4)
        Tw[:3, :3] = _quat_wxyz_to_R_by_hand(pose["rotation"])
        Tw[:3, 3] = pose["translation"]
        np.testing.assert_allclose(Tw, c.T_world_ego, atol=1e-9)
        assert (sd["width"], sd["height"], sd["fileformat"], sd["is_key_frame"]) == (c.width, c.height, "jpg", True)
        assert sd["filename"].startswith(f"samples/{sensor['channel']}/") and sd["filename"].endswith(".jpg")
        assert (tmp_path / sd["filename"]).read_bytes() == c.image_bytes
        stem = Path(sd["filename"]).stem
        assert (tmp_path / "depth" / sensor["channel"] / f"{stem}.png").read_bytes() == c.depth_bytes
        # prev/next chains per channel
        if sd["prev"]:
            p = by["sample_data"][sd["prev"]]
            assert p["next"] == sd["token"] and p["timestamp"] < sd["timestamp"]
            assert by["calibrated_sensor"][p["calibrated_sensor_token"]]["sensor_token"] == sensor["token"]
    assert len(seen) == len(frames)
    for sc in t["scene"]:
        chain, tok = [], sc["first_sample_token"]
        while tok:
            chain.append(tok)
            tok = by["sample"][tok]["next"]
        assert chain[-1] == sc["last_sample_token"] and len(chain) == sc["nbr_samples"]
        assert by["sample"][chain[0]]["prev"] == ""
    info = json.loads((tmp_path / "depth" / "depth_info.json").read_text())
    assert info["depth_scale_m_per_unit"] == 0.01


def test_nuscenes_schema_matches_real_tables(small_scenes, tmp_path, shared_data):
    write_nuscenes(small_scenes, tmp_path)
    ours = _read_tables(tmp_path, "v1.0-synthetic")
    real = _read_tables(shared_data / "nuscenes-one-sample", "v1.0-trimmed")
    for name in ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose"):
        assert set(real[name][0]) <= set(ours[name][0]), name
        for k in real[name][0]:
            assert type(real[name][0][k]) is type(ours[name][0][k]), (name, k)


def test_nuscenes_adapter_reads_the_written_set(small_scenes, tmp_path):
    from tritool.data.sources.nuscenes.source import NuScenesSource

    write_nuscenes(small_scenes, tmp_path)
    src = NuScenesSource(tmp_path)
    units = src.units()
    assert [u.id for u in units] == ["synth-a", "synth-b"]
    got = list(src.frames(units[0]))
    want = small_scenes["synth-a"]
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.timestamp_ns == w.timestamp_ns
        np.testing.assert_allclose(g.T_world_ego, w.T_world_ego, atol=1e-9)
        for gc in g.cameras:
            wc = w.camera(gc.name)
            assert gc.image_bytes == wc.image_bytes and gc.timestamp_ns == wc.timestamp_ns
            np.testing.assert_allclose(gc.T_ego_cam, wc.T_ego_cam, atol=1e-9)
            np.testing.assert_allclose(gc.T_world_ego, wc.T_world_ego, atol=1e-9)
            np.testing.assert_allclose(gc.K, wc.K, atol=1e-12)


# ------------------------------------------------------------------------------------- determinism
def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_generation_and_writing_are_byte_identical(tmp_path):
    a = generate_scene(3, n_frames=2, image_hw=SMALL)
    b = generate_scene(3, n_frames=2, image_hw=SMALL)
    for fa, fb in zip(a, b):
        for ca, cb in zip(fa.cameras, fb.cameras):
            assert ca.image_bytes == cb.image_bytes and ca.depth_bytes == cb.depth_bytes
    write_nuscenes({"s": a}, tmp_path / "one")
    write_nuscenes({"s": b}, tmp_path / "two")
    assert _tree(tmp_path / "one") == _tree(tmp_path / "two")


def test_write_sample_data_small_and_refuses_foreign_folders(tmp_path):
    kw = dict(n_frames=1, image_hw=(16, 24), scenes=(("synth-0000", 0), ("synth-0001", 1)), workers=1)
    s1 = write_sample_data(tmp_path / "sd", **kw)
    first = _tree(tmp_path / "sd")
    s2 = write_sample_data(tmp_path / "sd", **kw)  # rewrites its own folder
    assert _tree(tmp_path / "sd") == first and s1 == s2
    assert s1["nuscenes"]["scenes"] == ["synth-0000", "synth-0001"] and s1["nuscenes"]["images"] == 14
    assert s1["nuscenes"]["bytes"] == sum(len(v) for k, v in first.items() if k.startswith("nuscenes/"))
    (tmp_path / "other" / "nuscenes").mkdir(parents=True)
    (tmp_path / "other" / "nuscenes" / "keep.txt").write_text("not ours")
    with pytest.raises(TritoolError):
        write_sample_data(tmp_path / "other", **kw)
    assert (tmp_path / "other" / "nuscenes" / "keep.txt").exists()


def test_each_image_is_rendered_from_the_pose_at_its_own_timestamp():
    """A wall behind the ego: every wall pixel of CAM_REAR (fired 20 ms after the frame, ~0.2 m further on),
    lifted with its depth PNG, T_ego_cam and its own T_world_ego, lands on the wall face (PNG depth 1 cm)."""
    base = make_scene(4, empty=True)
    T_road_ego0 = base.trajectory.T_road_ego(0.0)
    c_road = T_road_ego0[:3, :3] @ np.array([-15.0, 0.0, 5.0]) + T_road_ego0[:3, 3]
    wall = Box("building", tuple(c_road), (1.0, 60.0, 10.0), yaw_of(T_road_ego0), (0.6, 0.6, 0.6),
               dict(floor_h=3.0, win_spacing=3.0, win_w_frac=0.5, win_h_frac=0.5, glass=(0.2, 0.2, 0.3),
                    lit_prob=0.0, roof=(0.3, 0.3, 0.3), shop=False))
    spec = base.with_objects([wall])
    frames = generate_scene(4, n_frames=2, image_hw=(80, 128), cameras=["CAM_REAR"], spec=spec)
    T_road_world = invert_T(spec.trajectory.T_world_road)
    for f in frames:
        c = f.cameras[0]
        assert c.timestamp_ns == f.timestamp_ns + 20_000_000
        d = decode_depth(c.depth_bytes, c.depth_scale).astype(np.float64)
        vv, uu = np.nonzero(d > 0)
        p_ego = unproject(c.K, c.T_ego_cam, np.stack([uu, vv], -1).astype(np.float64), d[vv, uu])
        high = p_ego[:, 2] > 0.5  # above the ground: the wall
        assert high.sum() > 500
        p_world = p_ego[high] @ c.T_world_ego[:3, :3].T + c.T_world_ego[:3, 3]
        p_road = p_world @ T_road_world[:3, :3].T + T_road_world[:3, 3]
        p_wall = (p_road - np.asarray(wall.center)) @ wall.R  # wall-local; the face towards the ego is x = +0.5
        assert np.abs(p_wall[:, 0] - 0.5).max() < 0.01


def test_render_view_through_given_rays_equals_the_pinhole_render():
    """render_view(rays_cam=...) (the f-theta fixture's path) with a pinhole's own rays gives the pinhole image
    and depth bit for bit: only the ray source and the box culling differ (whole image instead of rectangles)."""
    from tritool.geometry.camera import pixel_grid
    from tritool.synthetic.raycast import render_view
    from tritool.synthetic.rig import rig_cameras

    scene = make_scene(4)
    cam = rig_cameras()[0]
    K = cam.K(SMALL)
    T = scene.trajectory.T_road_ego(0.3) @ cam.T_ego_cam
    uv = pixel_grid(*SMALL)
    rays = np.concatenate([(uv - K[:2, 2]) / np.diag(K)[:2], np.ones(SMALL + (1,))], -1)
    rgb, depth = render_view(scene, K, T, SMALL, 0.3)
    rgb2, depth2 = render_view(scene, None, T, SMALL, 0.3, rays_cam=rays)
    np.testing.assert_array_equal(rgb2, rgb)
    np.testing.assert_array_equal(depth2, depth)
    assert (depth > 0).mean() > 0.3  # the view holds ground and boxes, not just sky


def test_street_sets_of_other_seeds_share_no_scene_with_the_bundled_one():
    assert street_scenes(12) == SAMPLE_SCENES
    assert SAMPLE_SCENES[2] == ("synth-0002", 2)
    assert street_scenes(3, seed=10000) == (("synth-10000", 10000), ("synth-10001", 10001), ("synth-10002", 10002))
    with pytest.raises(TritoolError):
        street_scenes(0)
    with pytest.raises(TritoolError):
        street_scenes(2, seed=-1)


def test_sample_data_cli_writes_n_scenes_of_a_seed(tmp_path):
    """`sample-data --scenes 2 --seed 500 --frames 1 --image-size 16x24`: scenes synth-0500 and synth-0501,
    rendered as generate_scene renders seeds 500 and 501 (the same JPEG bytes); no MCAP / Waymo copies (those
    hold the bundled set's synth-0000)."""
    from typer.testing import CliRunner

    from tritool.cli.app import app

    r = CliRunner().invoke(app, ["sample-data", "--out", str(tmp_path / "sd"), "--scenes", "2", "--seed", "500",
                                 "--frames", "1", "--image-size", "16x24", "--workers", "1"])
    assert r.exit_code == 0, r.output
    marker = json.loads((tmp_path / "sd" / "nuscenes" / ".tritool-synthetic").read_text())
    assert marker["scenes"] == [["synth-0500", 500], ["synth-0501", 501]]
    jpgs = sorted((tmp_path / "sd" / "nuscenes" / "samples" / "CAM_FRONT_WIDE").glob("*.jpg"))
    assert [p.name.split("__")[0] for p in jpgs] == ["synthetic-synth-0500", "synthetic-synth-0501"]
    expected = generate_scene(501, "synth-0501", n_frames=1, image_hw=(16, 24))[0].cameras[0].image_bytes
    assert jpgs[1].read_bytes() == expected
    assert not (tmp_path / "sd" / "mcap").exists()
    bad = CliRunner().invoke(app, ["sample-data", "--out", str(tmp_path / "sd2"), "--scenes", "0"])
    assert bad.exit_code != 0 and "at least 1 scene" in bad.output
