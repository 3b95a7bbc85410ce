"""`tritool view`: the .rrd read back with Rerun's reader: entity paths, row counts, timestamps, pinholes and
transforms against the shard's K and poses, images as stored / as the data path undistorts them, depth, and
with --run / --tokens the reconstructions (PSNR equal to eval-recon's), planes and trajectories."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tests.view.conftest import CAMS, COLOURS, DEPTH_M, EVAL_HW, FRAMES, H, W, K_of
from tests.view.rrd import blob, mat3, read_rrd, vec
from tritool.cli.app import app
from tritool.data.dataset import frame_inputs, load_views
from tritool.data.frame_shards import ShardSet
from tritool.engine.checkpoint import load_run
from tritool.geometry.grid import cell_boundaries_ego
from tritool.geometry.se3 import invert_T
from tritool.metrics.report import pca_basis, pca_colours
from tritool.tokens.reader import TokenDataset
from tritool.view.entities import Paths
from tritool.view.planes import cell_vertex_colours

runner = CliRunner()
P = Paths("c")


def _view(*args) -> str:
    res = runner.invoke(app, ["view", *map(str, args)])
    assert res.exit_code == 0, res.output
    return res.output


@pytest.fixture(scope="module")
def rig(colour_shards, tmp_path_factory):
    out = tmp_path_factory.mktemp("view") / "rig.rrd"
    _view(colour_shards, "--scenes", "c", "--out", out)
    return out, read_rrd(out)


@pytest.fixture(scope="module")
def with_run(colour_shards, colour_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("view_run")
    res = runner.invoke(app, ["export-tokens", str(colour_run), "--data", str(colour_shards), "--out",
                              str(out / "tokens"), "--patch", "4,4,2", "--past-s", "0.2", "--future-s", "0.3",
                              "--split", "val", "--loader-workers", "0"])
    assert res.exit_code == 0, res.output
    output = _view(colour_shards, "--run", colour_run, "--tokens", out / "tokens", "--out", out / "run.rrd")
    return out, read_rrd(out / "run.rrd"), output


def test_rig_entities_counts_and_timeline(rig, colour_shards):
    path, (static, temporal, blueprints) = rig
    cams = list(CAMS)
    want = {P.ego} | {p for c in cams for p in (P.camera(c), P.image(c))} | {P.image("FRONT") + "/depth"}
    assert set(temporal) == want
    assert set(static) == {P.world, P.ego_path, P.root + "/info", "/__properties"}
    assert blueprints == 1  # the layout travels in the file
    ds = ShardSet(colour_shards)
    frames = [ds.read_frame(r) for r in sorted(ds.refs(scenes=["c"]), key=lambda r: r.frame_index)]
    for entity, rows in temporal.items():
        assert [r["time"] for r in rows] == [f.timestamp_ns for f in frames], entity  # one row per frame
        assert [r["frame"] for r in rows] == [0, 1, 2]
    np.testing.assert_allclose(np.asarray(static[P.ego_path]["LineStrips3D:strips"][0]),
                               [f.T_world_ego[:3, 3] for f in frames], atol=1e-4)
    assert not [p.name for p in path.parent.iterdir() if p.name != path.name]  # no temporary file left


def test_pinholes_and_transforms_are_the_shards(rig, colour_shards):
    _, (_, temporal, _) = rig
    ds = ShardSet(colour_shards)
    frames = [ds.read_frame(r) for r in sorted(ds.refs(scenes=["c"]), key=lambda r: r.frame_index)]
    for i, fr in enumerate(frames):
        np.testing.assert_allclose(mat3(temporal[P.ego][i]["Transform3D:mat3x3"]), fr.T_world_ego[:3, :3], atol=1e-6)
        np.testing.assert_allclose(vec(temporal[P.ego][i]["Transform3D:translation"]), fr.T_world_ego[:3, 3], rtol=1e-6)
        for j, cam in enumerate(CAMS):
            c = fr.camera(cam)
            row = temporal[P.image(cam)][i]
            # K in Rerun's pixel convention: the principal point half a pixel further (pixel 0 spans [0, 1])
            K = K_of(j)
            np.testing.assert_allclose(mat3(row["Pinhole:image_from_camera"]), K + [[0, 0, .5], [0, 0, .5], [0, 0, 0]],
                                       atol=1e-5)
            np.testing.assert_array_equal(c.K, K)
            assert vec(row["Pinhole:resolution"]).tolist() == [W, H]
            # the camera where it was when its image was taken, in the frame's ego: inv(T_w_ref) T_w_img T_ego_cam
            T = invert_T(fr.T_world_ego) @ c.T_world_ego @ c.T_ego_cam
            got = temporal[P.camera(cam)][i]
            np.testing.assert_allclose(mat3(got["Transform3D:mat3x3"]), T[:3, :3], atol=1e-6)
            np.testing.assert_allclose(vec(got["Transform3D:translation"]), T[:3, 3], atol=1e-5)
            if CAMS[cam][1] > 0:  # an image 4 or 8 ms after the frame: its own pose made a difference
                assert np.abs(T[:3, 3] - c.T_ego_cam[:3, 3]).max() > 0.01


def test_images_as_stored_or_undistorted_and_depth(rig, colour_shards):
    _, (_, temporal, _) = rig
    ds = ShardSet(colour_shards)
    fr = ds.read_frame(sorted(ds.refs(scenes=["c"]), key=lambda r: r.frame_index)[1])
    front = temporal[P.image("FRONT")][1]
    assert blob(front["EncodedImage:blob"]) == fr.camera("FRONT").image_bytes  # undistorted: as stored
    assert front["EncodedImage:media_type"] == ["image/jpeg"]
    # distorted: the data path's undistorted image (re-encoded), under the pinhole K it was undistorted to
    fl = temporal[P.image("FRONT_LEFT")][1]
    got = cv2.cvtColor(cv2.imdecode(np.frombuffer(blob(fl["EncodedImage:blob"]), np.uint8), cv2.IMREAD_COLOR),
                       cv2.COLOR_BGR2RGB).astype(int)
    want, K, _ = load_views(fr.camera("FRONT_LEFT"), [None], as_arrays=True)[0]
    assert blob(fl["EncodedImage:blob"]) != fr.camera("FRONT_LEFT").image_bytes
    border = want.sum(axis=2) < 0.5 * sum(COLOURS["FRONT_LEFT"])  # the undistortion's dark rim ...
    assert border.sum() >= 20
    near_want = np.abs(got - want.astype(int))[border].mean()  # ... is in the logged image (JPEG q90)
    near_stored = np.abs(got - np.array(COLOURS["FRONT_LEFT"]))[border].mean()  # where the stored one is solid
    assert near_want < 0.3 * near_stored, (near_want, near_stored)
    assert np.abs(got - want.astype(int)).mean() < 6
    np.testing.assert_array_equal(K, fr.camera("FRONT_LEFT").K)
    d = temporal[P.image("FRONT") + "/depth"][1]
    assert blob(d["EncodedDepthImage:blob"]) == fr.camera("FRONT").depth_bytes  # 16-bit PNG as stored
    assert d["EncodedDepthImage:meter"] == [pytest.approx(100.0)]  # units per metre: 0.01 m steps
    png = cv2.imdecode(np.frombuffer(blob(d["EncodedDepthImage:blob"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and (png / 100.0 == DEPTH_M).all()


def test_run_renders_planes_and_trajectories(with_run, evaluated, colour_shards, colour_run):
    out, (static, temporal, _), output = with_run
    assert "scenes c, 3 frames, 3 cameras, rendered at 16x24" in output  # the run's held-out scene by default
    # PSNR / SSIM per camera and frame equal eval-recon's on the same frames (same data path, same model)
    _, metrics, _ = evaluated
    for cam in CAMS:
        ours = [r["Scalars:scalars"][0] for r in temporal[P.metric("psnr", cam)]]
        theirs = [r["psnr"] for r in sorted(metrics["per_image"], key=lambda r: r["frame_index"])
                  if r["camera"] == cam and r["cam_set"] == "all" and r["resolution"] == "16x24"
                  and r["method"] == "triplane"]
        np.testing.assert_allclose(ours, theirs, rtol=1e-9)
        ssim_ours = [r["Scalars:scalars"][0] for r in temporal[P.metric("ssim", cam)]]
        assert len(ssim_ours) == FRAMES and all(-1 <= s <= 1 for s in ssim_ours)
        for kind in ("recon", "error", "depth"):
            assert len(temporal[f"{P.render(cam)}/{kind}"]) == FRAMES
        K_render = mat3(temporal[P.render(cam)][0]["Pinhole:image_from_camera"])
        assert vec(temporal[P.render(cam)][0]["Pinhole:resolution"]).tolist() == [EVAL_HW[1], EVAL_HW[0]]
        assert K_render[0, 0] == pytest.approx(K_of(list(CAMS).index(cam))[0, 0] * EVAL_HW[1] / W, rel=1e-6)
    # planes: the cells' corners are the grid's boundaries; colours: the first frame's PCA, for every frame
    run = load_run(colour_run)
    spec = run.model.grid_spec
    xy = static[P.plane("xy")]
    pos = np.asarray(xy["Mesh3D:vertex_positions"])
    sx, sy, sz = spec.shape
    assert pos.shape == (4 * sx * sy, 3) and len(xy["Mesh3D:triangle_indices"]) == 2 * sx * sy
    bx, by = cell_boundaries_ego(spec.x), cell_boundaries_ego(spec.y)
    np.testing.assert_allclose(pos[:4], [[bx[0], by[0], 0], [bx[1], by[0], 0], [bx[1], by[1], 0], [bx[0], by[1], 0]],
                               atol=1e-5)
    assert bx[1] - bx[0] > bx[sx // 2 + 1] - bx[sx // 2]  # an outer cell is wider than an inner one
    ds = ShardSet(colour_shards)
    frames = [ds.read_frame(r) for r in sorted(ds.refs(scenes=["c"]), key=lambda r: r.frame_index)]
    planes = []
    for fr in frames:
        item = frame_inputs(fr, list(CAMS), EVAL_HW, motion_compensation=run.cfg.train.motion_compensation)
        with torch.no_grad():
            planes.append([p[0].numpy() for p in run.model.encode(item["images"][None], item["K"][None],
                                                                 item["T_ego_cam"][None])])
    basis = pca_basis(planes[0])
    for k, name in enumerate(("xy", "xz", "yz")):
        rows = temporal[P.plane(name)]
        assert len(rows) == FRAMES
        want = cell_vertex_colours(pca_colours(planes[1][k], basis))
        got = np.asarray(rows[1]["Mesh3D:vertex_colors"], np.uint64)
        np.testing.assert_array_equal((got >> 24) & 255, want[:, 0])  # packed RGBA
        np.testing.assert_array_equal((got >> 16) & 255, want[:, 1])
    boxes = static[P.grid]
    np.testing.assert_allclose(np.asarray(boxes["Boxes3D:half_sizes"])[1],
                               [(hi - lo) / 2 for lo, hi in spec.extent_m], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(boxes["Boxes3D:half_sizes"])[0],
                               [(hi - lo) / 2 for lo, hi in spec.inner_extent_m], rtol=1e-6)
    # trajectories: the export's valid waypoints, past up to now and future from now, on the ground
    td = TokenDataset(out / "tokens")
    past = td.manifest["trajectory"]["past_steps"]
    for i in range(FRAMES):
        row = td.read_columns([k for k in range(len(td)) if td.read_columns(k, ["frame_index"])["frame_index"] == i][0],
                              ["traj_xy", "traj_valid"])
        xy_t = np.asarray(row["traj_xy"]).reshape(-1, 2)
        valid = np.asarray(row["traj_valid"])
        for part, sel in (("past", slice(0, past + 1)), ("future", slice(past, None))):
            strips = temporal[P.trajectory(part)][i].get("LineStrips3D:strips", [])
            pts = [p for s in strips for p in s]
            want = [[x, y, 0.0] for (x, y), v in zip(xy_t[sel], valid[sel]) if v]
            if len(want) > 1:
                np.testing.assert_allclose(pts, want, atol=1e-6)
            else:
                assert pts == []
    assert (~np.asarray(td.read_columns(0, ["traj_valid"])["traj_valid"])).any()  # the first frame has no past


def test_two_scenes_two_cameras(colour_shards, tmp_path):
    _view(colour_shards, "--scenes", "a,c", "--cams", "2", "--frames", "1:3", "--out", tmp_path / "two.rrd")
    static, temporal, _ = read_rrd(tmp_path / "two.rrd")
    for scene in ("a", "c"):
        p = Paths(scene)
        assert {e for e in temporal if e.startswith(p.root + "/")} == {
            p.ego, p.camera("FRONT"), p.image("FRONT"), p.image("FRONT") + "/depth", p.camera("FRONT_LEFT"),
            p.image("FRONT_LEFT")}
        assert [r["frame"] for r in temporal[p.ego]] == [1, 2]
        assert static[p.root + "/info"]["TextDocument:media_type"] == ["text/plain"]
    assert temporal[Paths("a").ego][0]["time"] < temporal[Paths("c").ego][0]["time"]  # each scene's own stamps


@pytest.mark.parametrize("args,msg", [
    (["--out", "x.txt"], "must name a .rrd file"),
    (["--scenes", "nope", "--out", "x.rrd"], "unknown scene"),
    (["--frames", "5:9", "--out", "x.rrd"], "no frames of scene"),
    (["--frames", "0,7", "--out", "x.rrd"], "has no frame(s) [7]"),
    (["--frames", "a-b", "--out", "x.rrd"], "must be START:STOP or I,J,K"),
    (["--cams", "NOPE", "--out", "x.rrd"], "unknown camera"),
    (["--resolution", "8x8", "--out", "x.rrd"], "needs --run"),
    (["--spawn", "--serve", "--out", "x.rrd"], "choose one"),
])
def test_bad_options_are_one_line_and_write_nothing(colour_shards, tmp_path, monkeypatch, args, msg):
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["view", str(colour_shards), *args])
    assert res.exit_code == 2 and msg in res.output, res.output
    assert list(tmp_path.iterdir()) == []


def test_spawn_without_a_display_fails_before_work(colour_shards, tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = runner.invoke(app, ["view", str(colour_shards), "--spawn", "--out", str(tmp_path / "x.rrd")])
    assert res.exit_code == 2 and "needs a display" in res.output and not (tmp_path / "x.rrd").exists()


def test_tokens_of_other_shards_are_refused(colour_shards, with_run, tmp_path):
    from tests.view.conftest import ColourSource
    from tritool.jobs.ingest import IngestOptions, ingest

    other = tmp_path / "other"
    ingest(ColourSource(scenes=("c",)), other, IngestOptions(val_scenes=["c"], command="t"))
    out, _, _ = with_run
    res = runner.invoke(app, ["view", str(other), "--tokens", str(out / "tokens"), "--out", str(tmp_path / "x.rrd")])
    assert res.exit_code == 2 and "exported from other shards" in res.output and not (tmp_path / "x.rrd").exists()
