"""Waymo v1 (TFRecord + Frame protobuf) and v2 (Parquet components): real samples and round trips."""

import json
import pickle
import shutil
import struct

import numpy as np
import pytest

from tests.data.io_frames import assert_same_frames, make_frames
from tritool.data.frame import Frame
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.data.sources import open_source
from tritool.data.sources.base import BadRecord
from tritool.data.sources.waymo.tfrecord import crc32c, crc32c_py, encode_record, iter_records, masked_crc32c, scan_records
from tritool.data.sources.waymo.v1 import WaymoV1Options, WaymoV1Source, message_classes, parse_frame
from tritool.data.sources.waymo.v2 import WaymoV2Options, WaymoV2Source, read_vehicle_poses
from tritool.synthetic.write_waymo_v1 import write_waymo_v1_tfrecord
from tritool.synthetic.write_waymo_v2 import write_waymo_v2
from tritool.geometry.se3 import rotation_error

V1 = "waymo-v1-one-frame/pvps_data_one_frame.tfrecord"
V2_POSE = "waymo-v2-vehicle-pose/10023947602400723454_1120_000_1140_000.parquet"


def read_all(src, unit=None):
    out = list(src.frames(unit or src.units()[0]))
    return [o for o in out if isinstance(o, Frame)], [o for o in out if isinstance(o, BadRecord)]


# -------------------------------------------------------------------------------------- TFRecord


def test_crc32c_known_vector_and_mask():
    assert crc32c(b"123456789") == 0xE3069283
    assert crc32c_py(b"123456789") == 0xE3069283  # the fallback when google-crc32c is not installed
    blob = bytes(range(256)) * 3 + b"tail"
    assert crc32c_py(blob) == crc32c(blob)
    crc = crc32c(b"")
    assert masked_crc32c(b"") == ((((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF)


def test_record_framing_round_trip_and_problems(tmp_path):
    p = tmp_path / "x.tfrecord"
    p.write_bytes(b"".join(encode_record(x) for x in (b"a", b"bb" * 100, b"")))
    assert list(iter_records(p)) == [b"a", b"bb" * 100, b""]
    data = bytearray(p.read_bytes())
    data[17 + 12 + 5] ^= 0x01  # a payload byte of record 1: its data CRC fails, record 2 still found
    p.write_bytes(bytes(data))
    got = [(i, pl, prob) for i, _, pl, prob in scan_records(p)]
    assert got[0] == (0, b"a", None) and got[1][1] is None and "data CRC" in got[1][2] and got[2] == (2, b"", None)
    p.write_bytes(bytes(data[:-3]))  # truncated
    assert "truncated" in list(scan_records(p))[-1][3]


# ------------------------------------------------------------------------------ real v1 frame


def _wire_fields(b: bytes):
    """Minimal independent protobuf wire parser: [(field number, wire type, value)]."""
    out, i = [], 0

    def varint(i):
        r = s = 0
        while True:
            c = b[i]
            i += 1
            r |= (c & 0x7F) << s
            s += 7
            if not c & 0x80:
                return r, i

    while i < len(b):
        key, i = varint(i)
        fn, wt = key >> 3, key & 7
        if wt == 0:
            v, i = varint(i)
        elif wt == 1:
            v, i = struct.unpack("<d", b[i:i + 8])[0], i + 8
        elif wt == 5:
            v, i = b[i:i + 4], i + 4
        elif wt == 2:
            n, i = varint(i)
            v, i = b[i:i + n], i + n
        else:
            raise ValueError(wt)
        out.append((fn, wt, v))
    return out


def test_field_numbers_match_the_real_frame(shared_data):
    """Our descriptor's field numbers agree with a raw wire-level reading of the real record."""
    payload = next(iter_records(shared_data / V1))
    top = _wire_fields(payload)
    msg = parse_frame(payload)
    by = lambda fs, n: [v for f, _, v in fs if f == n]  # noqa: E731
    assert by(top, 2) == [msg.timestamp_micros]  # Frame.timestamp_micros = 2 (varint)
    assert [v for f, _, v in _wire_fields(by(top, 3)[0])] == list(msg.pose.transform)  # pose = 3, transform = 1
    ctx = _wire_fields(by(top, 1)[0])  # context = 1
    assert by(ctx, 1)[0].decode() == msg.context.name  # Context.name = 1
    cals = [_wire_fields(c) for c in by(ctx, 2)]  # camera_calibrations = 2
    assert len(cals) == 5
    for raw, cal in zip(cals, msg.context.camera_calibrations):
        assert by(raw, 1) == [cal.name] and by(raw, 2) == list(cal.intrinsic)  # name = 1, intrinsic = 2
        assert by(raw, 4) == [cal.width] and by(raw, 5) == [cal.height] and by(raw, 6) == [cal.rolling_shutter_direction]
        assert [v for _, _, v in _wire_fields(by(raw, 3)[0])] == list(cal.extrinsic.transform)  # extrinsic = 3
    imgs = [_wire_fields(x) for x in by(top, 4)]  # images = 4
    for raw, img in zip(imgs, msg.images):
        assert by(raw, 1) == [img.name] and by(raw, 2) == [img.image]  # name = 1, image = 2
        assert by(raw, 5) == [img.pose_timestamp] and by(raw, 6) == [img.shutter]
        assert by(raw, 7) == [img.camera_trigger_time] and by(raw, 8) == [img.camera_readout_done_time]
        vel = _wire_fields(by(raw, 4)[0])  # velocity = 4: v_x..v_z float (wire 5), w_x..w_z double (wire 1)
        assert [wt for _, wt, _ in vel] == [5, 5, 5, 1, 1, 1]
        assert by(vel, 4) == [img.velocity.w_x]
        assert [v for _, _, v in _wire_fields(by(raw, 3)[0])] == list(img.pose.transform)  # pose = 3
    assert msg.images[0].image[:3] == b"\xff\xd8\xff"


EXPECTED_AXIS = {  # where each Waymo camera's optical axis (T_ego_cam[:3, 2]) points in the ego frame
    "FRONT": (1, 0), "FRONT_LEFT": (np.sqrt(0.5), np.sqrt(0.5)), "FRONT_RIGHT": (np.sqrt(0.5), -np.sqrt(0.5)),
    "SIDE_LEFT": (0, 1), "SIDE_RIGHT": (0, -1),
}


def test_real_v1_frame_cameras_point_where_their_names_say(shared_data):
    src = open_source(shared_data / V1, "auto")
    assert isinstance(src, WaymoV1Source)
    frames, bad = read_all(src)
    assert bad == [] and len(frames) == 1
    f = frames[0]
    assert f.scene == "1024360143612057520_3580_000_3600_000" and f.timestamp_ns == 1553735853462203000
    assert [c.name for c in f.cameras] == list(EXPECTED_AXIS)
    for c in f.cameras:
        axis = c.T_ego_cam[:3, 2]
        np.testing.assert_allclose(axis[:2], EXPECTED_AXIS[c.name], atol=0.08, err_msg=c.name)
        assert abs(axis[2]) < 0.1
        assert c.T_ego_cam[2, 1] < -0.95  # image y (down) points down in the ego frame
        assert c.T_ego_cam[2, 3] > 1.5  # mounted on the roof, ~2 m up
        assert (c.width, c.height) == ((1920, 1280) if c.name.startswith("FRONT") else (1920, 886))
        assert c.image_format == "jpeg" and c.distortion_model == "plumb_bob" and c.distortion.shape == (5,)
        assert 1900 < c.K[0, 0] < 2200 and abs(c.K[0, 2] - 960) < 40
        extra = json.loads(c.extra_json)
        assert extra["rolling_shutter_direction"] == "LEFT_TO_RIGHT" and 0 < extra["shutter"] < 0.01
        assert abs(c.timestamp_ns - f.timestamp_ns) < 100_000_000
        assert rotation_error(c.T_world_ego[:3, :3]) < 1e-6


def test_real_v1_ingest(shared_data, tmp_path):
    m = ingest(open_source(shared_data / V1, "waymo-v1"), tmp_path / "out", IngestOptions(command="t"))
    assert m["totals"]["frames"] == 1 and len(m["rig"]) == 5
    assert m["rig"][0]["name"] == "FRONT"  # front-facing first
    f = next(ShardSet(tmp_path / "out").iter_frames())
    assert len(f.camera("FRONT").image_bytes) == 446413  # passed through, not re-encoded


# ---------------------------------------------------------------------------------- round trips


def test_v1_round_trip(tmp_path):
    frames = make_frames(3)
    frames[0].cameras[0].extra_json = json.dumps({"rolling_shutter_direction": "TOP_TO_BOTTOM", "shutter": 0.004})
    path = write_waymo_v1_tfrecord(frames, tmp_path / "seg.tfrecord")
    src = WaymoV1Source(path)
    got, bad = read_all(src)
    assert bad == []
    assert_same_frames(got, frames)
    extra = json.loads(got[0].cameras[0].extra_json)
    assert extra["rolling_shutter_direction"] == "TOP_TO_BOTTOM" and extra["shutter"] == 0.004
    assert pickle.loads(pickle.dumps(src)).camera_filter is None
    got, _ = read_all(WaymoV1Source(path, WaymoV1Options(cameras="FRONT,SIDE_LEFT")))
    assert [c.name for c in got[0].cameras] == ["FRONT", "SIDE_LEFT"]


def test_v2_round_trip(tmp_path):
    frames = make_frames(5)
    write_waymo_v2(frames, tmp_path / "v2", row_group_size=4)
    src = open_source(tmp_path / "v2", "auto")
    assert isinstance(src, WaymoV2Source) and [u.id for u in src.units()] == ["scene-a"]
    got, bad = read_all(src)
    assert bad == []
    assert_same_frames(got, frames)
    pickle.loads(pickle.dumps(src))
    m = ingest(src, tmp_path / "out", IngestOptions(command="t"))
    assert m["totals"]["frames"] == 5


def test_real_v2_vehicle_pose(shared_data, tmp_path):
    poses = read_vehicle_poses(shared_data / V2_POSE)
    assert len(poses) == 199
    ts = sorted(poses)
    assert 0.09 < np.median(np.diff(ts)) / 1e6 < 0.11  # 10 Hz
    T = poses[1552440195362591]
    np.testing.assert_allclose(T[:3, 3], [860.5947875976562, 15568.6748046875, -651.4409790039062])
    assert all(rotation_error(p[:3, :3]) < 1e-5 and np.allclose(p[3], [0, 0, 0, 1]) for p in poses.values())
    # A segment with synthetic images at the real timestamps + the real (float32) vehicle_pose file.
    frames = make_frames(3)
    seg = "10023947602400723454_1120_000_1140_000"
    for f, t in zip(frames, ts):
        off = t * 1000 - f.timestamp_ns
        f.timestamp_ns += off
        for c in f.cameras:
            c.timestamp_ns += off
    write_waymo_v2(frames, tmp_path / "v2", segment=seg)
    shutil.copy(shared_data / V2_POSE, tmp_path / "v2" / "vehicle_pose" / f"{seg}.parquet")  # tmp only
    got, bad = read_all(WaymoV2Source(tmp_path / "v2"))
    # the real file has 199 poses; our 3 frames pick theirs
    assert bad == [] and len(got) == 3
    np.testing.assert_allclose(got[0].T_world_ego, T)
    m = ingest(WaymoV2Source(tmp_path / "v2"), tmp_path / "out", IngestOptions(command="t"))
    assert m["totals"]["frames"] == 3  # float32 rotations pass the ingest validator


def test_v2_without_vehicle_pose_uses_camera_pose(tmp_path):
    frames = make_frames(2)
    write_waymo_v2(frames, tmp_path / "v2")
    (tmp_path / "v2" / "vehicle_pose" / "scene-a.parquet").unlink()
    src = WaymoV2Source(tmp_path / "v2")
    got, bad = read_all(src)
    assert bad == []
    np.testing.assert_allclose(got[0].T_world_ego, frames[0].cameras[0].T_world_ego)
    assert "no vehicle_pose" in src.describe()["notes"]["scene-a"][0]


def test_v2_missing_camera_image_row_is_a_bad_record(tmp_path):
    frames = make_frames(3)
    del frames[1].cameras[2]
    write_waymo_v2(frames, tmp_path / "v2")
    got, bad = read_all(WaymoV2Source(tmp_path / "v2"))
    assert len(got) == 2 and len(bad) == 1 and "SIDE_LEFT" in bad[0].reason


def test_v1_frame_message_classes_are_proto2_with_presence():
    M = message_classes()
    f = M["Frame"]()
    assert not f.HasField("pose")
    f.pose.transform.extend([0.0] * 16)
    assert f.HasField("pose")
    with pytest.raises(Exception):
        parse_frame(b"\xff\xff\xff")


def test_scene_filters(tmp_path):
    write_waymo_v1_tfrecord(make_frames(1, scene="seg1"), tmp_path / "v1" / "segment-seg1_with_camera_labels.tfrecord")
    write_waymo_v1_tfrecord(make_frames(1, scene="seg2"), tmp_path / "v1" / "segment-seg2_with_camera_labels.tfrecord")
    assert [u.id for u in open_source(tmp_path / "v1", "auto", dict(scenes=["seg2"])).units()] == [
        "segment-seg2_with_camera_labels.tfrecord"]
    with pytest.raises(Exception, match="seg9"):
        WaymoV1Source(tmp_path / "v1", WaymoV1Options(scenes="seg9")).units()
    write_waymo_v2(make_frames(1, scene="s1"), tmp_path / "v2")
    write_waymo_v2(make_frames(1, scene="s2"), tmp_path / "v2")
    assert [u.id for u in WaymoV2Source(tmp_path / "v2", WaymoV2Options(scenes=["s2"])).units()] == ["s2"]
    assert [u.id for u in WaymoV2Source(tmp_path / "v2").units()] == ["s1", "s2"]
