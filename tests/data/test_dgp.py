"""--format dgp (issue 24 item 1): the real shared scene (cameras, K, poses, timestamps, its MCAP copy, LiDAR
depth by hand from the raw points) and the synthetic fixture of `tritool sample-data --scenario dgp`
(every value against what the writer was given)."""

from __future__ import annotations

import dataclasses
import json
from collections import defaultdict

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.data.io_frames import assert_same_frames
from tritool.data.frame import Frame
from tritool.data.images import decode_depth
from tritool.data.sources import BadRecord, open_source
from tritool.data.sources.dgp import DgpOptions, DgpSource
from tritool.data.sources.dgp.records import timestamp_us
from tritool.data.sources.lidar import LIDAR_DEPTH_SCALE
from tritool.errors import TritoolError
from tritool.geometry.depth import points_depth_image
from tritool.geometry.se3 import invert_T

DGP = "dgp-scene-3cam"
CAMS = ["CAMERA_01", "CAMERA_05", "CAMERA_06"]


def _frames(src) -> list[Frame]:
    out = []
    for u in src.units():
        for f in src.frames(u):
            assert not isinstance(f, BadRecord), f
            out.append(f)
    return out


def _T(pose: dict) -> np.ndarray:
    """DGP Pose -> 4x4 through scipy (x, y, z, w order): a quaternion path independent of tritool's."""
    r, t = pose["rotation"], pose["translation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([r["qx"], r["qy"], r["qz"], r["qw"]]).as_matrix()
    T[:3, 3] = [t["x"], t["y"], t["z"]]
    return T


def _nearest_per_pixel(p_cam: np.ndarray, K: np.ndarray, W: int, H: int) -> dict:
    """{(row, col): nearest z} by a plain loop: the depth a camera should get from points in its frame."""
    best = {}
    for x, y, z in p_cam:
        if z <= 0:
            continue
        u = K[0, 0] * x / z + K[0, 1] * y / z + K[0, 2]
        v = K[1, 1] * y / z + K[1, 2]
        col, row = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        if 0 <= col < W and 0 <= row < H and z < best.get((row, col), np.inf):
            best[(row, col)] = z
    return best


# ------------------------------------------------------------------------------------------ real scene
def test_real_scene_cameras_K_poses_timestamps(shared_data):
    root = shared_data / DGP
    src = open_source(root, "auto")
    assert src.format == "dgp" and [u.id for u in src.units()] == ["scene_01"]  # in train and val: read once
    frames = _frames(src)
    # file names are the Timestamps as DGP reports them (us); the scene stores 100 ns ticks (year 2463 else)
    assert [f.timestamp_ns for f in frames] == [15569195938203752 * 100, 15569195939203480 * 100,
                                                 15569195940203574 * 100]
    assert [[c.timestamp_ns for c in f.cameras] for f in frames] == [
        [15569195938415230 * 100] * 3, [15569195939415230 * 100] * 3, [15569195940415242 * 100] * 3]
    assert src.unit_report(src.units()[0])["timestamps"].startswith("100 ns ticks")
    f0 = frames[0]
    assert [c.name for c in f0.cameras] == CAMS and all(c.width == 1936 and c.height == 1216 for c in f0.cameras)
    np.testing.assert_array_equal(f0.camera("CAMERA_01").K, [[2167.6926048451924, 0.0, 951.519334127026],
                                                             [0.0, 2156.230994942208, 604.9892891421556],
                                                             [0.0, 0.0, 1.0]])
    calib = json.loads(next((root / "scene_01" / "calibration").glob("*.json")).read_text())
    scene = json.loads(next((root / "scene_01").glob("scene_*.json")).read_text())
    data = {d["key"]: d for d in scene["data"]}
    first = [data[k] for k in min(scene["samples"], key=lambda s: s["id"]["timestamp"])["datum_keys"]]
    for c in f0.cameras:
        T_vehicle_cam = _T(calib["extrinsics"][calib["names"].index(c.name)])
        np.testing.assert_allclose(c.T_ego_cam, T_vehicle_cam, atol=1e-12)
        T_world_cam = _T(next(d for d in first if d["id"]["name"] == c.name)["datum"]["image"]["pose"])
        np.testing.assert_allclose(c.T_world_ego, T_world_cam @ np.linalg.inv(T_vehicle_cam), atol=1e-9)
        np.testing.assert_allclose(c.T_world_ego, f0.T_world_ego, atol=1e-6)  # the LIDAR's, to float precision
    # OpenCV camera axes: CAMERA_01 looks forward (+x), its x axis points right (-y), y down (-z)
    R = f0.camera("CAMERA_01").T_ego_cam[:3, :3]
    np.testing.assert_allclose(R[:, 2], [1.000, 0.027, -0.011], atol=1e-3)
    np.testing.assert_allclose(R[:, 0], [0.027, -1.000, -0.013], atol=1e-3)
    assert R[2, 1] < -0.999
    # the frame's pose is the LIDAR's (identity extrinsic here) at the sample's timestamp
    lidar = next(d for d in first if d["id"]["name"] == "LIDAR")["datum"]["point_cloud"]["pose"]["translation"]
    np.testing.assert_array_equal(f0.T_world_ego[:3, 3], [lidar["x"], lidar["y"], lidar["z"]])


def test_real_scene_agrees_with_its_mcap_copy(shared_data):
    """../shared/data/real-3cam-3frames.mcap holds the same frames (another converter): same JPEG bytes,
    camera timestamps, K and T_ego_cam; per-image ego poses within a micrometre."""
    dgp = _frames(open_source(shared_data / DGP, "dgp"))
    mcap = _frames(open_source(shared_data / "real-3cam-3frames.mcap", "mcap"))
    assert len(dgp) == len(mcap) == 3
    for a, b in zip(dgp, mcap):
        for ca, cb in zip(a.cameras, b.cameras):
            assert (ca.name, ca.timestamp_ns, ca.image_bytes) == (cb.name, cb.timestamp_ns, cb.image_bytes)
            np.testing.assert_array_equal(ca.K, cb.K)
            np.testing.assert_allclose(ca.T_ego_cam, cb.T_ego_cam, atol=1e-12)
            np.testing.assert_allclose(ca.T_world_ego, cb.T_world_ego, atol=1e-6)


def test_real_scene_depth_by_hand_from_the_raw_points(shared_data):
    root = shared_data / DGP
    frame = _frames(open_source(root, "dgp"))[0]
    scene = json.loads(next((root / "scene_01").glob("scene_*.json")).read_text())
    data = {d["key"]: d for d in scene["data"]}
    sample = min(scene["samples"], key=lambda s: s["id"]["timestamp"])
    datums = {data[k]["id"]["name"]: data[k]["datum"] for k in sample["datum_keys"]}
    cloud = np.load(root / "scene_01" / datums["LIDAR"]["point_cloud"]["filename"], allow_pickle=False)["data"]
    assert cloud.shape == (40733, 4) and datums["LIDAR"]["point_cloud"]["point_format"][:3] == ["X", "Y", "Z"]
    collisions = 0
    for name in CAMS:
        cam = frame.camera(name)
        T_cam_lidar = np.linalg.inv(_T(datums[name]["image"]["pose"])) @ _T(datums["LIDAR"]["point_cloud"]["pose"])
        p_cam = cloud[:, :3] @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]
        best = _nearest_per_pixel(p_cam, cam.K, 1936, 1216)
        depth = decode_depth(cam.depth_bytes, cam.depth_scale)
        assert cam.depth_scale == LIDAR_DEPTH_SCALE and depth.shape == (1216, 1936)
        rows, cols = np.nonzero(depth)
        assert set(zip(rows.tolist(), cols.tolist())) == set(best)  # every landed pixel, no other
        got = depth[rows, cols]
        want = np.array([best[rc] for rc in zip(rows.tolist(), cols.tolist())])
        assert np.abs(got - want).max() <= LIDAR_DEPTH_SCALE / 2 + 1e-4
        # by hand at a few pixels: the nearest return, the farthest, and pixels several points share
        by_pixel = defaultdict(list)
        for x, y, z in p_cam[p_cam[:, 2] > 0]:
            u = cam.K[0, 0] * x / z + cam.K[0, 2]  # skew is 0 in this calibration
            v = cam.K[1, 1] * y / z + cam.K[1, 2]
            by_pixel[(int(np.floor(v + 0.5)), int(np.floor(u + 0.5)))].append(z)
        shared = [rc for rc, zs in by_pixel.items() if rc in best and len(zs) > 1 and max(zs) - min(zs) > 0.5]
        collisions += len(shared)
        for rc in [min(best, key=best.get), max(best, key=best.get), *shared[:3]]:
            assert abs(float(depth[rc]) - min(by_pixel[rc])) <= LIDAR_DEPTH_SCALE / 2 + 1e-4, (name, rc)
        assert depth[0, 0] == 0 and 3000 < len(best) < 12000
    assert collisions > 0  # the nearest-wins rule was exercised


def test_dataset_json_file_splits_and_options(shared_data):
    root = shared_data / DGP
    src = open_source(root / "scene_dataset_v1.0.json", "auto")  # the dataset JSON itself
    assert src.format == "dgp" and [u.id for u in src.units()] == ["scene_01"]
    assert [u.id for u in open_source(root, "dgp", {"splits": "val"}).units()] == ["scene_01"]
    with pytest.raises(TritoolError, match=r"no scenes in split\(s\) \['test'\]"):
        open_source(root, "dgp", {"splits": "test"}).units()
    with pytest.raises(TritoolError, match=r"unknown split\(s\) \['tain'\]"):
        DgpOptions(splits="tain")
    with pytest.raises(TritoolError, match=r"unknown camera\(s\) \['CAMERA_9'\]"):
        open_source(root, "dgp", {"cameras": "CAMERA_01,CAMERA_9"}).units()
    with pytest.raises(TritoolError, match=r"unknown scene\(s\) \['scene_02'\]"):
        open_source(root, "dgp", {"scenes": "scene_02"}).units()
    one = _frames(open_source(root, "dgp", {"cameras": "CAMERA_05", "lidar_depth": "false"}))
    assert [c.name for c in one[0].cameras] == ["CAMERA_05"] and one[0].cameras[0].depth_bytes is None
    # the 100 ns reading forced gives the same; read as written, the samples are 1 s apart
    as_written = _frames(open_source(root, "dgp", {"timestamps": "as-written", "lidar_depth": False}))
    assert as_written[0].timestamp_ns == 15569195938203752 * 1000
    assert timestamp_us("2463-05-15T00:38:58.203752Z") == 15569195938203752
    assert timestamp_us("2019-05-03T21:39:53.8203752Z") == 1556919593820375  # ns digits cut, as ToMicroseconds
    assert timestamp_us("2019-05-03 21:39:53Z") is None


# ---------------------------------------------------------------------------------- synthetic fixture
@pytest.fixture(scope="module")
def synth_dgp(tmp_path_factory):
    from tritool.synthetic.write_dgp import write_dgp_sample

    out = tmp_path_factory.mktemp("dgp") / "dgp"
    return out, write_dgp_sample(out, scenes=1, frames=2, image_hw=(48, 80),
                                 cameras=["CAM_FRONT_WIDE", "CAM_FRONT_LEFT", "CAM_REAR"])


def test_synthetic_scene_reads_back_what_was_written(synth_dgp):
    from tritool.synthetic.write_dgp import T_VEHICLE_LIDAR

    out, written = synth_dgp
    src = open_source(out, "auto")
    assert isinstance(src, DgpSource) and [u.id for u in src.units()] == ["dgp-0000"]
    got = _frames(src)
    want = written["frames_by_scene"]["dgp-0000"]
    # timestamps (100 ns ticks recognised: the fixture writes them as DDAD does), poses, K, image bytes; the
    # reader lists cameras by name (ingest puts them in rig order)
    assert_same_frames(got, [dataclasses.replace(w, cameras=sorted(w.cameras, key=lambda c: c.name)) for w in want])
    for f, w, sweep in zip(got, want, written["sweeps_by_scene"]["dgp-0000"]):
        for c in f.cameras:
            cw = w.camera(c.name)
            # depth: the written sweep through the writer's own poses (LiDAR at the frame time, the camera at
            # its exposure, the ego moving between), quantised as the PNG stores it
            T_lidar_cam = invert_T(w.T_world_ego @ T_VEHICLE_LIDAR) @ cw.T_world_ego @ cw.T_ego_cam
            want_d = points_depth_image(sweep[:, :3], T_lidar_cam, cw.K, cw.width, cw.height)
            want_d = np.round(want_d / LIDAR_DEPTH_SCALE) * LIDAR_DEPTH_SCALE
            got_d = decode_depth(c.depth_bytes, c.depth_scale)
            np.testing.assert_allclose(got_d, want_d, atol=1e-4)
            # and the points lie on the rendered surfaces: against the ground-truth depth of the camera
            gt = decode_depth(cw.depth_bytes, cw.depth_scale)
            both = (got_d > 0) & (gt > 0)
            assert both.sum() > 100 and np.median(np.abs(got_d[both] - gt[both]) / gt[both]) < 0.02


def test_synthetic_skew_reaches_K(synth_dgp, tmp_path):
    import shutil

    out, _ = synth_dgp
    copy = tmp_path / "dgp"
    shutil.copytree(out, copy)
    calib_path = next((copy / "dgp-0000" / "calibration").glob("*.json"))
    calib = json.loads(calib_path.read_text())
    calib["intrinsics"][calib["names"].index("CAM_REAR")]["skew"] = 1.25
    calib_path.write_text(json.dumps(calib))
    f = _frames(open_source(copy, "dgp", {"lidar_depth": False}))[0]
    assert f.camera("CAM_REAR").K[0, 1] == 1.25 and f.camera("CAM_FRONT_WIDE").K[0, 1] == 0.0


def test_selection_options_resume_and_other_options_do_not(tmp_path):
    """--scenes and the splits select units: a second run with more resumes the first's; --cameras changes
    what a unit holds: refused naming it."""
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.synthetic.write_dgp import write_dgp_sample

    src = tmp_path / "dgp"
    write_dgp_sample(src, scenes=2, frames=1, image_hw=(24, 32), cameras=["CAM_FRONT_WIDE", "CAM_REAR"])
    out = tmp_path / "out"
    first = ingest(open_source(src, "dgp", {"splits": "val"}), out, IngestOptions(command="t"))
    assert first["units"] == ["dgp-0001"]
    done = []
    both = ingest(open_source(src, "dgp", {"scenes": "dgp-0000,dgp-0001"}), out, IngestOptions(command="t"),
                  progress=lambda unit, n, total: done.append((unit, n)))
    assert both["units"] == ["dgp-0000", "dgp-0001"] and done[0] == ("skip", 1)
    with pytest.raises(TritoolError, match=r"made with --cameras null, this run has \[\"CAM_REAR\"\]"):
        ingest(open_source(src, "dgp", {"cameras": "CAM_REAR"}), out, IngestOptions(command="t"))
