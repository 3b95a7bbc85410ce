"""nuScenes adapter on the real trimmed sample (../shared/data/nuscenes-one-sample) and its faults."""

import json
import shutil

import cv2
import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.data.sources import open_source
from tritool.errors import TritoolError
from tritool.geometry import camera, se3

runner = CliRunner()


@pytest.fixture
def nus(shared_data, tmp_path):
    """A writable copy of the real one-sample layout."""
    dst = tmp_path / "nus"
    shutil.copytree(shared_data / "nuscenes-one-sample", dst)
    return dst


def _ingest(root, out, **kw):
    return ingest(open_source(root, "nuscenes"), out, IngestOptions(command="test", **kw))


def test_real_sample_ingests_and_validates(nus, tmp_path):
    out = tmp_path / "shards"
    r = runner.invoke(app, ["ingest", str(nus), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "detected layout: nuscenes" in r.output
    m = json.loads((out / "manifest.json").read_text())
    assert [c["name"] for c in m["rig"]] == [
        "CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_BACK"]
    assert m["scenes"][0]["name"] == "scene-0061" and m["totals"]["frames"] == 1
    r = runner.invoke(app, ["inspect", str(out), "--validate"])
    assert r.exit_code == 0, r.output
    assert "valid" in r.output

    # Images pass through byte-for-byte; calibration equals the table (quaternion w,x,y,z, ego<-sensor).
    frame = next(ShardSet(out).iter_frames())
    front = frame.camera("CAM_FRONT")
    src_file = next((nus / "samples" / "CAM_FRONT").glob("*.jpg"))
    assert front.image_bytes == src_file.read_bytes()
    assert front.timestamp_ns == 1532402927612460 * 1000
    cs = {c["token"]: c for c in json.loads((nus / "v1.0-trimmed" / "calibrated_sensor.json").read_text())}
    sd = next(s for s in json.loads((nus / "v1.0-trimmed" / "sample_data.json").read_text())
              if "CAM_FRONT__" in s["filename"])
    rec = cs[sd["calibrated_sensor_token"]]
    np.testing.assert_allclose(front.T_ego_cam, se3.T_from_quat_wxyz(rec["rotation"], rec["translation"]))
    np.testing.assert_allclose(front.K, rec["camera_intrinsic"])
    # Frame pose: the ego_pose at the sample timestamp (the LIDAR_TOP one).
    ep = {e["timestamp"]: e for e in json.loads((nus / "v1.0-trimmed" / "ego_pose.json").read_text())}
    lidar_pose = ep[1532402927647951]
    np.testing.assert_allclose(frame.T_world_ego, se3.T_from_quat_wxyz(lidar_pose["rotation"], lidar_pose["translation"]))


def test_reprojection_front_and_front_left(nus):
    """An ego point in the overlap of CAM_FRONT and CAM_FRONT_LEFT projects consistently into both."""
    frame = next(open_source(nus, "nuscenes").frames(open_source(nus, "nuscenes").units()[0]))
    p = np.array([12.0, 6.5, 0.8])
    front, left = frame.camera("CAM_FRONT"), frame.camera("CAM_FRONT_LEFT")
    uv_f, z_f, vis_f = camera.project(front.K, front.T_ego_cam, p)
    uv_l, z_l, vis_l = camera.project(left.K, left.T_ego_cam, p)
    # Hand check: CAM_FRONT is ~straight ahead at (1.70, 0.02, 1.51) with fx=1266.4, cx=816.3, cy=491.5, so
    # u ~ 816.3 - 1266.4 * 6.48 / 10.30 = 19, v ~ 491.5 + 1266.4 * 0.71 / 10.30 = 579 (its 0.3° yaw and
    # small pitch move this by ~10 px).
    assert abs(uv_f[0] - 19.0) < 15 and abs(uv_f[1] - 579.0) < 15
    np.testing.assert_allclose(uv_f, [29.20891093, 570.80909638], atol=1e-6)
    np.testing.assert_allclose(uv_l, [1429.46621005, 564.31377956], atol=1e-6)
    assert vis_f and vis_l and camera.in_image(uv_f, 1600, 900) and camera.in_image(uv_l, 1600, 900)
    # Independent reference: OpenCV's projectPoints with (rvec, tvec) of T_cam_ego.
    for cam, uv in ((front, uv_f), (left, uv_l)):
        T = se3.invert_T(cam.T_ego_cam)
        ref, _ = cv2.projectPoints(p[None], cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], cam.K, None)
        np.testing.assert_allclose(uv, ref.ravel(), atol=1e-6)
    # Lifting the CAM_FRONT pixel at its depth and projecting into CAM_FRONT_LEFT lands on the same pixel.
    p_back = camera.unproject(front.K, front.T_ego_cam, uv_f, z_f)
    np.testing.assert_allclose(camera.project(left.K, left.T_ego_cam, p_back)[0], uv_l, atol=1e-6)


def test_shards_open_with_plain_pyarrow(nus, tmp_path):
    out = tmp_path / "s"
    _ingest(nus, out)
    m = json.loads((out / "manifest.json").read_text())
    table = pa.ipc.open_file(str(out / m["shards"][0]["file"])).read_all()
    assert table.num_rows == 1
    cams = table.column("cameras")[0].as_py()
    assert [c["name"] for c in cams][:1] == ["CAM_FRONT"] and len(cams[0]["K"]) == 9
    duckdb = pytest.importorskip("duckdb")  # DuckDB scans the Arrow table in place
    frames = table  # noqa: F841 (referenced by name in the SQL)
    assert duckdb.sql("SELECT count(*), min(frame_index) FROM frames").fetchall() == [(1, 0)]
    assert duckdb.sql("SELECT len(cameras) FROM frames").fetchall() == [(6,)]


def _only(out):
    return sorted(p.name for p in out.rglob("*") if p.is_file()) if out.exists() else []


def test_corrupt_jpeg_one_line_error_no_output(nus, tmp_path):
    img = next((nus / "samples" / "CAM_BACK").glob("*.jpg"))
    img.write_bytes(img.read_bytes()[:5000])  # truncated
    out = tmp_path / "s"
    r = runner.invoke(app, ["ingest", str(nus), "--format", "nuscenes", "--out", str(out)])
    assert r.exit_code == 2
    line = r.output.strip().splitlines()[-1]
    assert line.startswith("error:") and img.name in line and "corrupt JPEG" in line
    assert "Traceback" not in r.output
    assert not (out / "manifest.json").exists() and not list(out.glob("*.arrow")) if out.exists() else True
    # --skip-bad: reported and counted, and then there is nothing usable left in this one-frame scene.
    r = runner.invoke(app, ["ingest", str(nus), "--out", str(out), "--skip-bad"])
    assert r.exit_code == 2 and "no usable frames (1 skipped)" in r.output


def test_missing_calibrated_sensor_row(nus, tmp_path):
    p = nus / "v1.0-trimmed" / "calibrated_sensor.json"
    sd = json.loads((nus / "v1.0-trimmed" / "sample_data.json").read_text())
    front_cs = next(s for s in sd if "CAM_FRONT__" in s["filename"])["calibrated_sensor_token"]
    p.write_text(json.dumps([c for c in json.loads(p.read_text()) if c["token"] != front_cs]))
    with pytest.raises(TritoolError) as e:
        _ingest(nus, tmp_path / "s")
    assert front_cs in str(e.value) and "sample_data.json" in str(e.value)
    assert _only(tmp_path / "s") == []


def test_nan_translation(nus, tmp_path):
    p = nus / "v1.0-trimmed" / "calibrated_sensor.json"
    rows = json.loads(p.read_text())
    cam = next(r for r in rows if r["camera_intrinsic"])
    cam["translation"][1] = float("nan")
    p.write_text(json.dumps(rows))
    with pytest.raises(TritoolError) as e:
        _ingest(nus, tmp_path / "s")
    assert "NaN" in str(e.value) and "calibrated_sensor.json" in str(e.value) and cam["token"] in str(e.value)
    assert _only(tmp_path / "s") == []


def test_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    r = runner.invoke(app, ["ingest", str(tmp_path / "empty"), "--out", str(tmp_path / "s")])
    assert r.exit_code == 2 and "cannot tell the layout" in r.output and str(tmp_path / "empty") in r.output
    r = runner.invoke(app, ["ingest", str(tmp_path / "empty"), "--format", "nuscenes", "--out", str(tmp_path / "s")])
    assert r.exit_code == 2 and "no nuScenes version folder" in r.output
    assert not (tmp_path / "s").exists()
