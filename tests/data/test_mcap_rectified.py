"""MCAP rectified camera topics: which pinhole (K + D, or P[:, :3] with no distortion) a camera gets, and
that the choice is recorded in its extra_json (rule: tritool/data/sources/mcap/camera.py)."""

import json

import numpy as np
import pytest

from tests.data.io_frames import CAMS, make_frames
from tritool.data.frame import Frame
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.data.sources import open_source
from tritool.data.sources.base import BadRecord
from tritool.data.sources.mcap.camera import topic_kind
from tritool.data.sources.mcap.source import McapOptions, McapSource
from tritool.data.sources.mcap.write import write_mcap
from tritool.geometry import camera
from tritool.geometry.se3 import invert_T

# A rectified projection per camera, unlike every K of make_frames (fx 20 + j, fy 21 + j, cx 15.75, cy 11).
P = {name: np.array([[16.0 + j, 0, 15.0, 0], [0, 17.0 + j, 11.5, 0], [0, 0, 1, 0]]) for j, name in enumerate(CAMS)}


def read(path, **kw):
    src = McapSource(path, McapOptions(**kw))
    out = list(src.frames(src.units()[0]))
    return [o for o in out if isinstance(o, Frame)], [o for o in out if isinstance(o, BadRecord)]


def extra(cam) -> dict:
    return json.loads(cam.extra_json)


def test_topic_kind():
    assert topic_kind("/cam/image_rect") == topic_kind("/cam/image_rect_color/compressed") == "rect"
    assert topic_kind("/camera/color/image_rect_raw") == "rect"  # RealSense: rectified, raw transport
    assert topic_kind("/CAM_FRONT/image_rect_compressed") == "rect"
    assert topic_kind("/cam/image_raw") == topic_kind("/cam/image_raw/compressed") == "raw"
    assert topic_kind("/cam/image") == topic_kind("/cam/compressed") == topic_kind("/rectified/image") == ""


@pytest.mark.parametrize("encoding", ["protobuf", "json", "ros2"])
@pytest.mark.parametrize("topic", ["/{cam}/image_rect", "/{cam}/image_rect_color/compressed"])
def test_rectified_topic_uses_P_and_no_distortion(tmp_path, encoding, topic):
    frames = make_frames(2)  # plumb_bob D != 0: K + D would undistort the rectified image again
    path = write_mcap(frames, tmp_path / "a.mcap", encoding, image_topic=topic, projection=P)
    got, bad = read(path)
    assert bad == [] and len(got) == 2
    for cam in got[0].cameras:
        np.testing.assert_array_equal(cam.K, P[cam.name][:, :3])
        assert cam.distortion_model == "none" and cam.distortion.size == 0
        assert extra(cam)["intrinsics"] == "P" and "image_rect" in extra(cam)["intrinsics_rule"]
        assert "rectification_R_applied" not in extra(cam)
    want = {c.name: c.T_ego_cam for c in frames[0].cameras}  # R = identity: extrinsics unchanged
    for cam in got[0].cameras:
        np.testing.assert_allclose(cam.T_ego_cam, want[cam.name], atol=1e-12)


@pytest.mark.parametrize("encoding", ["protobuf", "ros2"])
def test_zero_D_and_P_unlike_K_on_a_plain_topic_uses_P(tmp_path, encoding):
    frames = make_frames(2, distortion=False)
    path = write_mcap(frames, tmp_path / "a.mcap", encoding, projection=P)  # topic /<cam>/image
    got, bad = read(path)
    assert bad == []
    for cam in got[0].cameras:
        np.testing.assert_array_equal(cam.K, P[cam.name][:, :3])
        assert cam.distortion_model == "none"
        assert extra(cam)["intrinsics"] == "P" and "D is zero" in extra(cam)["intrinsics_rule"]


@pytest.mark.parametrize("distortion", [True, False])
def test_raw_topic_keeps_K_and_D(tmp_path, distortion):
    """image_raw carries unrectified images: K (and D) as given, even when D is zero and P differs."""
    frames = make_frames(2, distortion=distortion)
    path = write_mcap(frames, tmp_path / "a.mcap", "protobuf", image_topic="/{cam}/image_raw", projection=P)
    got, bad = read(path)
    assert bad == []
    for cam, want in zip(got[0].cameras, frames[0].cameras):
        np.testing.assert_array_equal(cam.K, want.K)
        assert cam.distortion_model == want.distortion_model
        np.testing.assert_allclose(cam.distortion, want.distortion, rtol=0, atol=0)
        assert extra(cam) == {"topic": f"/{cam.name}/image_raw", "frame_id": f"{cam.name}_optical_frame",
                              "intrinsics": "K+D", "intrinsics_rule": "unrectified topic (image_raw*): K and D as given"}


def test_plain_topic_with_distortion_keeps_K_and_D(tmp_path):
    frames = make_frames(2)
    path = write_mcap(frames, tmp_path / "a.mcap", "json", projection=P)  # D != 0: not rectified
    got, _ = read(path)
    for cam, want in zip(got[0].cameras, frames[0].cameras):
        np.testing.assert_array_equal(cam.K, want.K)
        assert cam.distortion_model == "plumb_bob" and extra(cam)["intrinsics"] == "K+D"


def test_rectification_rotation_goes_into_the_extrinsic(tmp_path):
    """Stereo-style R (rotation about the optical y axis by 0.1 rad): a world point lands on the pixel ROS
    defines for the rectified image, P[:, :3] @ R @ X_camera, through tritool's K and T_ego_cam."""
    a = 0.1
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    frames = make_frames(2)
    path = write_mcap(frames, tmp_path / "a.mcap", "ros2", image_topic="/{cam}/image_rect", projection=P,
                      rectification={"FRONT": R})
    got, bad = read(path)
    assert bad == []
    front, front_tf = got[0].camera("FRONT"), frames[0].camera("FRONT").T_ego_cam
    R_T = np.eye(4)
    R_T[:3, :3] = R.T
    np.testing.assert_allclose(front.T_ego_cam, front_tf @ R_T, atol=1e-12)
    assert extra(front)["rectification_R_applied"] is True
    assert "rectification_R_applied" not in extra(got[0].camera("FRONT_LEFT"))
    p_ego = np.array([6.0, 0.7, 1.2])  # ahead of FRONT (at x = 1.5, looking along +x)
    X = (invert_T(front_tf) @ np.append(p_ego, 1.0))[:3]
    uvw = P["FRONT"][:, :3] @ R @ X
    uv, z, vis = camera.project(front.K, front.T_ego_cam, p_ego)
    np.testing.assert_allclose(uv, uvw[:2] / uvw[2], atol=1e-9)
    assert vis


def test_rectified_topic_without_a_usable_P_and_with_distortion_is_refused(tmp_path):
    frames = make_frames(2)
    path = write_mcap(frames, tmp_path / "a.mcap", "protobuf", image_topic="/{cam}/image_rect",
                      projection={**P, "FRONT_LEFT": np.zeros((3, 4))})
    got, bad = read(path)  # reported once, that camera left out of the rig; the others' frames are kept
    assert len(bad) == 1 and bad[0].where.endswith("topic /FRONT_LEFT/image_rect")
    assert "camera FRONT_LEFT" in bad[0].reason and "no usable P" in bad[0].reason and "left out" in bad[0].reason
    assert len(got) == 2 and [c.name for c in got[0].cameras] == ["FRONT", "SIDE_LEFT"]


def test_rectified_topic_without_P_but_zero_D_uses_K(tmp_path):
    frames = make_frames(2, distortion=False)
    path = write_mcap(frames, tmp_path / "a.mcap", "json", image_topic="/{cam}/image_rect",
                      projection={n: np.zeros((3, 4)) for n in CAMS})
    got, bad = read(path)
    assert bad == []
    for cam, want in zip(got[0].cameras, frames[0].cameras):
        np.testing.assert_array_equal(cam.K, want.K)
        assert cam.distortion_model == "none" and extra(cam)["intrinsics"] == "K"


def test_choice_reaches_the_shards(tmp_path):
    path = write_mcap(make_frames(2), tmp_path / "in" / "a.mcap", "protobuf", image_topic="/{cam}/image_rect",
                      projection=P)
    ingest(open_source(tmp_path / "in", "mcap"), tmp_path / "out", IngestOptions(command="t"))
    frame = next(ShardSet(tmp_path / "out").iter_frames())
    cam = frame.camera("FRONT")
    np.testing.assert_array_equal(cam.K, P["FRONT"][:, :3])
    assert extra(cam)["intrinsics"] == "P" and path.exists()
