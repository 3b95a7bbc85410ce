"""nuScenes frame pose: `Frame.T_world_ego` is the ego pose at `Frame.timestamp_ns` (SPEC §1), in keyframe and
sweep mode, on the real one-sample layout (../shared/data) and the repo's synthetic sample."""

import json
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp
from typer.testing import CliRunner

from tritool.cli.app import app
from tritool.data.frame_shards import ShardSet
from tritool.data.sources import open_source
from tritool.geometry import se3

runner = CliRunner()


def _poses_by_ts(tables) -> dict:
    return {e["timestamp"]: e for e in json.loads((tables / "ego_pose.json").read_text())}


def _T(row) -> np.ndarray:
    return se3.T_from_quat_wxyz(row["rotation"], row["translation"])


@pytest.fixture
def nus(shared_data, tmp_path):
    dst = tmp_path / "nus"
    shutil.copytree(shared_data / "nuscenes-one-sample", dst)
    return dst


def test_sweeps_frame_pose_is_the_anchor_time_pose_cli(nus, tmp_path):
    """`ingest --sweeps`: the frame is stamped with CAM_FRONT's image and carries the ego pose of that
    instant (not CAM_BACK's, the alphabetically first camera, 25 ms later)."""
    out = tmp_path / "s"
    r = runner.invoke(app, ["ingest", str(nus), "--sweeps", "--out", str(out)])
    assert r.exit_code == 0, r.output
    frame = next(ShardSet(out).iter_frames())
    assert frame.timestamp_ns == 1532402927612460 * 1000 == frame.camera("CAM_FRONT").timestamp_ns
    want = _T(_poses_by_ts(nus / "v1.0-trimmed")[1532402927612460])
    np.testing.assert_array_equal(frame.T_world_ego, want)
    np.testing.assert_array_equal(frame.camera("CAM_FRONT").T_world_ego, want)
    # CAM_BACK's pose differs (what the frame carried before): the assertion above can fail.
    assert np.abs(frame.camera("CAM_BACK").T_world_ego[:3, 3] - want[:3, 3]).max() > 0.05
    m = json.loads((out / "manifest.json").read_text())
    assert m["source"]["units"]["scene-0061"]["frame_pose"] == {"anchor_ego_pose": 1}


def test_sweeps_on_the_synthetic_sample_with_another_anchor(repo_root):
    """Every frame of the repo sample with anchor CAM_FRONT_WIDE (not first by name): frame pose == the
    ego_pose row at the frame timestamp, exactly."""
    root = repo_root / "sample_data" / "nuscenes"
    poses = _poses_by_ts(root / "v1.0-synthetic")
    src = open_source(root, "nuscenes", dict(sweeps=True, anchor_camera="CAM_FRONT_WIDE"))
    unit = src.units()[0]
    frames = list(src.frames(unit))
    assert len(frames) == 8
    for f in frames:
        assert f.camera("CAM_FRONT_WIDE").timestamp_ns == f.timestamp_ns
        assert f.cameras[0].name == "CAM_FRONT_LEFT" and f.cameras[0].timestamp_ns != f.timestamp_ns
        np.testing.assert_array_equal(f.T_world_ego, _T(poses[f.timestamp_ns // 1000]))
    assert src.unit_report(unit) == {"frame_pose": {"anchor_ego_pose": 8}}


def _drop_lidar_pose(nus):
    p = nus / "v1.0-trimmed" / "ego_pose.json"
    p.write_text(json.dumps([e for e in json.loads(p.read_text()) if e["timestamp"] != 1532402927647951]))


def test_keyframe_without_a_pose_at_the_sample_time_takes_the_anchor_camera(nus):
    """Trimmed tables without the LIDAR_TOP ego_pose and no pose after the sample time: the frame takes
    CAM_FRONT's timestamp and pose together (never the sample time with another camera's pose)."""
    _drop_lidar_pose(nus)
    src = open_source(nus, "nuscenes")
    unit = src.units()[0]
    frame = next(src.frames(unit))
    assert frame.timestamp_ns == 1532402927612460 * 1000
    np.testing.assert_array_equal(frame.T_world_ego, _T(_poses_by_ts(nus / "v1.0-trimmed")[1532402927612460]))
    assert src.unit_report(unit) == {"frame_pose": {"anchor_camera_timestamp": 1}}


def test_keyframe_pose_interpolated_between_the_poses_around_it(nus):
    """Sample time between CAM_FRONT (…612460) and CAM_FRONT_RIGHT (…620339), no pose exactly there: slerp +
    linear at alpha = 3940 / 7879, checked against scipy's Slerp and a hand lerp of the translations."""
    _drop_lidar_pose(nus)
    p = nus / "v1.0-trimmed" / "sample.json"
    rows = json.loads(p.read_text())
    rows[0]["timestamp"] = 1532402927616400
    p.write_text(json.dumps(rows))
    src = open_source(nus, "nuscenes")
    frame = next(src.frames(src.units()[0]))
    assert frame.timestamp_ns == 1532402927616400 * 1000
    poses = _poses_by_ts(nus / "v1.0-trimmed")
    a, b = poses[1532402927612460], poses[1532402927620339]
    alpha = 3940 / 7879
    t_want = [a["translation"][k] + alpha * (b["translation"][k] - a["translation"][k]) for k in range(3)]
    np.testing.assert_allclose(frame.T_world_ego[:3, 3], t_want, rtol=0, atol=1e-9)
    wxyz = np.array([a["rotation"], b["rotation"]])
    slerp = Slerp([0.0, 1.0], Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]))  # scipy is x, y, z, w
    np.testing.assert_allclose(frame.T_world_ego[:3, :3], slerp([alpha]).as_matrix()[0], rtol=0, atol=1e-12)
    assert src.unit_report(src.units()[0]) == {"frame_pose": {"interpolated": 1}}
