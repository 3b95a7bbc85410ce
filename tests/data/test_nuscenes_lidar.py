"""nuScenes --lidar-depth (issue 24 item 1): LIDAR_TOP projected into each camera through world (the
lidar's and each camera's own ego pose), checked by hand on the shared sample's one sweep."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.data.test_dgp import _nearest_per_pixel
from tritool.data.images import decode_depth
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.sources import BadRecord, open_source
from tritool.data.sources.lidar import LIDAR_DEPTH_SCALE
from tritool.data.sources.nuscenes import NuScenesOptions
from tritool.errors import TritoolError

NUS = "nuscenes-one-sample"


def _T(rec: dict) -> np.ndarray:
    """nuScenes translation + rotation (w, x, y, z) -> 4x4 through scipy (scalar last)."""
    w, x, y, z = rec["rotation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = rec["translation"]
    return T


def _table(root, name):
    return {r["token"]: r for r in json.loads((root / "v1.0-trimmed" / f"{name}.json").read_text())}


def test_lidar_top_depth_by_hand(shared_data):
    root = shared_data / NUS
    src = open_source(root, "nuscenes", {"lidar_depth": True})
    unit = src.units()[0]
    assert any(f.endswith(".pcd.bin") for f in unit.files)  # the sweep is one of the unit's input files
    frames = [f for f in src.frames(unit)]
    assert len(frames) == 1 and not isinstance(frames[0], BadRecord)
    sd, cs, ego = _table(root, "sample_data"), _table(root, "calibrated_sensor"), _table(root, "ego_pose")
    lidar = next(r for r in sd.values() if "LIDAR_TOP" in r["filename"])
    raw = np.fromfile(root / lidar["filename"], dtype="<f4")
    assert raw.size == 34688 * 5  # x, y, z, intensity, ring
    pts = raw.reshape(-1, 5)[:, :3].astype(np.float64)
    T_world_lidar = _T(ego[lidar["ego_pose_token"]]) @ _T(cs[lidar["calibrated_sensor_token"]])
    total = 0
    for cam in frames[0].cameras:
        rec = next(r for r in sd.values() if f"/{cam.name}/" in r["filename"])
        assert rec["timestamp"] != lidar["timestamp"]  # each camera fires at its own time: through world
        T_world_cam = _T(ego[rec["ego_pose_token"]]) @ _T(cs[rec["calibrated_sensor_token"]])
        T_cam_lidar = np.linalg.inv(T_world_cam) @ T_world_lidar
        K = np.asarray(cs[rec["calibrated_sensor_token"]]["camera_intrinsic"])
        best = _nearest_per_pixel(pts @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3], K, 1600, 900)
        depth = decode_depth(cam.depth_bytes, cam.depth_scale)
        assert cam.depth_scale == LIDAR_DEPTH_SCALE and depth.shape == (900, 1600)
        rows, cols = np.nonzero(depth)
        assert set(zip(rows.tolist(), cols.tolist())) == set(best)
        for rc in [min(best, key=best.get), max(best, key=best.get), sorted(best)[len(best) // 2]]:
            assert abs(float(depth[rc]) - best[rc]) <= LIDAR_DEPTH_SCALE / 2 + 1e-4, (cam.name, rc)
        assert json.loads(cam.extra_json)["depth"]["from"] == "LIDAR_TOP"
        total += len(best)
    assert src.unit_report(unit)["lidar_depth"] == {"beyond_range": 0, "frames": 1, "pixels": total, "points": 34688}


def test_lidar_depth_option_keeps_old_part_records_and_replaces_depth_labels(repo_root, tmp_path):
    # an option added after part records carried fingerprints: off, the fingerprint is unchanged
    assert "lidar_depth" not in NuScenesOptions().fingerprint()
    assert NuScenesOptions(lidar_depth=True).fingerprint()["lidar_depth"] is True
    # the bundled synthetic nuScenes copy has depth/ labels and no LiDAR: asked for LiDAR depth, it has none
    src = open_source(repo_root / "sample_data" / "nuscenes", "nuscenes", {"lidar_depth": True, "scenes": "synth-0000"})
    f = next(iter(src.frames(src.units()[0])))
    assert all(c.depth_bytes is None for c in f.cameras)
    plain = open_source(repo_root / "sample_data" / "nuscenes", "nuscenes", {"scenes": "synth-0000"})
    assert all(c.depth_bytes for c in next(iter(plain.frames(plain.units()[0]))).cameras)


@pytest.mark.parametrize("damage, match", [
    (lambda p: p.unlink(), "cannot read point cloud"),
    (lambda p: p.write_bytes(p.read_bytes()[:-3]), "is not a whole number of points"),
])
def test_bad_sweep_is_one_line_or_skipped(shared_data, tmp_path, damage, match):
    import shutil

    root = tmp_path / "nus"
    shutil.copytree(shared_data / NUS, root)
    damage(next((root / "samples" / "LIDAR_TOP").glob("*.pcd.bin")))
    with pytest.raises(TritoolError, match=match) as e:
        ingest(open_source(root, "nuscenes", {"lidar_depth": True}), tmp_path / "o", IngestOptions(command="t"))
    assert "LIDAR_TOP" in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "o" / "manifest.json").exists()
    with pytest.raises(TritoolError, match=r"no usable frames \(1 skipped\)"):  # the sample's only frame
        ingest(open_source(root, "nuscenes", {"lidar_depth": True}), tmp_path / "s",
               IngestOptions(command="t", skip_bad=True))
