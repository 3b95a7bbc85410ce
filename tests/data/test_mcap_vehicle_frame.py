"""MCAP vehicle frame: base_link when the TF tree has it, else the deepest common ancestor of the camera
frames below the world-like frames, reported per unit in the manifest; --vehicle-frame overrides; no such
frame -> one line naming --vehicle-frame (rule: tritool/data/sources/mcap/tf.py)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.data.io_frames import Rz, make_frames
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.data.sources import open_source
from tritool.data.sources.mcap.tf import choose_vehicle_frame
from tritool.data.sources.mcap.tf_tree import TfTree
from tritool.data.sources.mcap.write import write_mcap
from tritool.errors import TritoolError
from tritool.geometry.se3 import make_T

runner = CliRunner()
CAMS = {"cam_a": (0.0, 0), "cam_b": (np.pi / 2, 4_000_000)}
T_WORLD_ODOM = make_T(Rz(0.5), [10.0, 2.0, 0.0])


def _ingest_cli(path, out, *flags):
    r = runner.invoke(app, ["ingest", str(path), "--format", "mcap", "--out", str(out), *flags])
    return r, (json.loads((out / "manifest.json").read_text()) if r.exit_code == 0 else None)


def test_chassis_below_odom_below_world(tmp_path):
    """world -> odom -> chassis -> {cam_a, cam_b}: chassis is the vehicle frame, world the world frame."""
    frames = make_frames(3, cams=CAMS)
    path = write_mcap(frames, tmp_path / "in" / "a.mcap", "protobuf", vehicle_frame="chassis", world_frame="odom",
                      extra_static_tf=[("world", "odom", T_WORLD_ODOM)])
    r, m = _ingest_cli(tmp_path / "in", tmp_path / "out")
    assert r.exit_code == 0, r.output
    unit = m["source"]["units"]["a.mcap"]
    assert unit["vehicle_frame"] == "chassis" and unit["world_frame"] == "world"
    assert unit["vehicle_frame_rule"] == ("no base_link: the deepest common ancestor of the camera frames "
                                          "['cam_a_optical_frame', 'cam_b_optical_frame']")
    assert m["source"]["vehicle_frame"].startswith("auto")
    got = list(ShardSet(tmp_path / "out").iter_frames())
    assert len(got) == 3
    for g, f in zip(got, frames):
        np.testing.assert_allclose(g.T_world_ego, T_WORLD_ODOM @ f.T_world_ego, atol=1e-9)
        for gc, fc in zip(g.cameras, f.cameras):
            np.testing.assert_allclose(gc.T_ego_cam, fc.T_ego_cam, atol=1e-9)
            np.testing.assert_allclose(gc.T_world_ego, T_WORLD_ODOM @ fc.T_world_ego, atol=1e-9)


def test_base_link_wins_over_a_deeper_common_ancestor(tmp_path):
    """odom -> base_link -> sensor_mount -> {cam_a, cam_b}: base_link (REP 105), not the mount; the
    extrinsic composes both static edges."""
    frames = make_frames(2, cams=CAMS)
    T_base_mount = make_T(Rz(0.1), [0.5, 0.0, 1.0])
    mount_cam = {c.name: np.linalg.inv(T_base_mount) @ c.T_ego_cam for c in frames[0].cameras}
    path = write_mcap(frames, tmp_path / "a.mcap", "json", world_frame="odom", omit_tf=set(CAMS),
                      extra_static_tf=[("base_link", "sensor_mount", T_base_mount)]
                      + [("sensor_mount", f"{n}_optical_frame", T) for n, T in mount_cam.items()])
    src = open_source(path, "mcap")
    got = [f for f in src.frames(src.units()[0])]
    assert len(got) == 2
    for gc, fc in zip(got[0].cameras, frames[0].cameras):
        np.testing.assert_allclose(gc.T_ego_cam, fc.T_ego_cam, atol=1e-9)
    rep = src.unit_report(src.units()[0])
    assert rep["vehicle_frame"] == "base_link" and rep["vehicle_frame_rule"] == "base_link is in the TF tree"


@pytest.mark.parametrize("layout", ["meet_at_odom", "separate_trees"])
def test_no_vehicle_frame_is_one_line_naming_the_flag(tmp_path, layout):
    """cam_b hangs off odom through `trailer` (the cameras meet only at odom), or off a tree of its own."""
    frames = make_frames(2, cams=CAMS)
    T = frames[0].camera("cam_b").T_ego_cam
    parent = "odom" if layout == "meet_at_odom" else "rig2"
    path = write_mcap(frames, tmp_path / "in" / "a.mcap", "protobuf", vehicle_frame="chassis", world_frame="odom",
                      omit_tf={"cam_b"}, extra_static_tf=[(parent, "trailer", np.eye(4)),
                                                          ("trailer", "cam_b_optical_frame", T)])
    with pytest.raises(TritoolError) as e:
        ingest(open_source(tmp_path / "in", "mcap"), tmp_path / "out", IngestOptions(command="t"))
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and "pass --vehicle-frame" in msg and "vehicle_frame=" not in msg
    why = "meet only at or above the world-like frame 'odom'" if layout == "meet_at_odom" else "no common ancestor"
    assert why in msg
    assert not (tmp_path / "out" / "manifest.json").exists()
    # --vehicle-frame overrides. Separate trees: cam_b is not connected to chassis (reported, left out);
    # meeting at odom: both cameras are reachable from chassis (through odom), so both are kept.
    r, m = _ingest_cli(tmp_path / "in", tmp_path / "o2", "--vehicle-frame", "chassis", "--skip-bad")
    assert r.exit_code == 0, r.output
    assert m["source"]["vehicle_frame"] == "chassis"
    assert m["source"]["units"]["a.mcap"]["vehicle_frame_rule"] == "given (--vehicle-frame / vehicle_frame=)"
    if layout == "separate_trees":
        assert [c["name"] for c in m["rig"]] == ["cam_a"]
        assert "--vehicle-frame names the vehicle frame" in m["skipped"][0]["reason"]
    else:
        assert [c["name"] for c in m["rig"]] == ["cam_a", "cam_b"] and m["skipped"] == []


def test_choose_vehicle_frame_by_hand():
    tf = TfTree()
    for parent, child in [("map", "odom"), ("odom", "chassis"), ("chassis", "mount"), ("mount", "cam_a"),
                          ("chassis", "cam_b"), ("cam_b", "cam_c")]:
        tf.add(parent, child, np.eye(4), static=True)
    assert choose_vehicle_frame(tf, ["cam_a", "cam_b"])[0] == "chassis"
    assert choose_vehicle_frame(tf, ["cam_a"])[0] == "mount"  # one camera: its parent
    assert choose_vehicle_frame(tf, ["cam_b", "cam_c"])[0] == "chassis"  # a camera's own frame is not the vehicle
    assert choose_vehicle_frame(tf, ["cam_a", "nowhere"])[0] == "mount"  # frames not in the tree are skipped
    assert choose_vehicle_frame(tf, ["cam_a", "cam_b"], world_frame="chassis")[0] is None  # named world
    assert choose_vehicle_frame(tf, ["odom"])[0] is None  # only map above it
    assert choose_vehicle_frame(tf, ["nowhere"]) == (
        None, "no base_link and none of the camera frames ['nowhere'] is in the TF tree")
    tf.add("chassis", "base_link", np.eye(4), static=True)
    assert choose_vehicle_frame(tf, ["cam_a", "cam_b"]) == ("base_link", "base_link is in the TF tree")
