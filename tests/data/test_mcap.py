"""MCAP adapter: write -> read round trips (Foxglove protobuf / JSON, ROS 2), grouping, mapping, raw pixels."""

import json
import pickle

import numpy as np
import pytest

from tests.data.io_frames import CAMS, assert_same_frames, make_frames
from tritool.data.frame import Frame
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.data.sources import open_source
from tritool.data.sources.base import BadRecord
from tritool.data.sources.mcap.source import McapOptions, McapSource, camera_names_for, pair_calibrations, raw_to_rgb8
from tritool.data.sources.mcap.write import write_mcap
from tritool.geometry.camera import T_WAYMOCAM_CVCAM


def read_all(src, unit=None):
    unit = unit or src.units()[0]
    out = list(src.frames(unit))
    return [o for o in out if isinstance(o, Frame)], [o for o in out if isinstance(o, BadRecord)]


@pytest.mark.parametrize("encoding", ["protobuf", "json", "ros2"])
def test_round_trip_compressed(tmp_path, encoding):
    frames = make_frames(4)
    path = write_mcap(frames, tmp_path / "log.mcap", encoding)
    src = open_source(path, "auto")
    assert isinstance(src, McapSource)
    got, bad = read_all(src)
    assert bad == []
    for f in frames:
        f.scene = "log"
    assert_same_frames(got, frames)
    assert [g.scene for g in got] == ["log"] * 4
    st = src.describe()["units"]["log.mcap"]
    assert st["world_frame"] == "map" and st["frames"] == 4
    assert {c["calibration_topic"] for c in st["cameras"].values()} == {f"/{n}/camera_info" for n in CAMS}


@pytest.mark.parametrize("encoding,raw_encoding", [("protobuf", "rgb8"), ("ros2", "bgr8"), ("json", "rgba8")])
def test_round_trip_raw_images_become_rgb8(tmp_path, encoding, raw_encoding):
    frames = make_frames(2, raw=True)
    path = write_mcap(frames, tmp_path / "raw.mcap", encoding, raw_encoding=raw_encoding)
    got, bad = read_all(McapSource(path))
    assert bad == []
    assert_same_frames(got, frames)  # bytes identical to the rgb8 originals, whatever the wire encoding
    assert got[0].cameras[0].image_format == "raw:rgb8"


def test_ingest_engine_and_shards(tmp_path, repo_root):
    import jsonschema

    frames = make_frames(3)
    path = write_mcap(frames, tmp_path / "in" / "drive.mcap", "protobuf")
    src = open_source(tmp_path / "in", "mcap")
    m = ingest(src, tmp_path / "out", IngestOptions(command="test"))
    assert m["totals"]["frames"] == 3 and m["skipped"] == []
    jsonschema.validate(m, json.loads((repo_root / "schemas" / "manifest.schema.json").read_text()))
    assert m["source"]["units"]["drive.mcap"]["frames"] == 3
    back = list(ShardSet(tmp_path / "out").iter_frames())
    for f in frames:
        f.scene = "drive"
        f.cameras.sort(key=lambda c: [c2["name"] for c2 in m["rig"]].index(c.name))
    assert_same_frames(back, frames)
    assert path.exists()


def test_adapter_is_picklable_and_workers(tmp_path):
    for i in range(2):
        write_mcap(make_frames(2, scene=f"s{i}"), tmp_path / "in" / f"log{i}.mcap", "json")
    src = McapSource(tmp_path / "in", McapOptions(sync_tolerance_ms=25,
                                                  camera_map={"/FRONT/image": "F", "/SIDE_LEFT/image": "L"}))
    clone = pickle.loads(pickle.dumps(src))
    assert clone.camera_map == src.camera_map and clone.sync_tolerance_ns == 25_000_000
    m = ingest(src, tmp_path / "out", IngestOptions(workers=2, command="test"))
    assert m["totals"]["frames"] == 4 and sorted(c["name"] for c in m["rig"]) == ["F", "L"]
    assert [s["name"] for s in m["scenes"]] == ["log0", "log1"]


def test_camera_map_selects_and_renames(tmp_path):
    path = write_mcap(make_frames(2), tmp_path / "a.mcap", "protobuf")
    got, bad = read_all(McapSource(path, McapOptions(camera_map='{"/FRONT/image": "cam_f"}')))
    assert bad == [] and [c.name for c in got[0].cameras] == ["cam_f"]
    got, _ = read_all(McapSource(path, McapOptions(camera_map="/FRONT/image=f,/SIDE_LEFT/image=l")))
    assert [c.name for c in got[0].cameras] == ["f", "l"]


def test_calibration_paired_by_frame_id_when_topics_differ(tmp_path):
    frames = make_frames(2)
    path = write_mcap(frames, tmp_path / "a.mcap", "ros2", image_topic="/sensors/{cam}/image_raw",
                      calibration_topic="/calib_{cam}")
    src = McapSource(path)
    got, bad = read_all(src)
    assert bad == []
    assert_same_frames(got, frames)
    cams = src.describe()["units"]["a.mcap"]["cameras"]
    assert cams["FRONT"]["calibration_topic"] == "/calib_FRONT"


def test_topic_naming_and_prefix_pairing():
    topics = ["/CAM_FRONT/image_rect_compressed", "/cam/left/image_raw", "/cam/right/image_raw/compressed"]
    assert camera_names_for(topics) == {topics[0]: "CAM_FRONT", topics[1]: "left", topics[2]: "right"}
    calibs = ["/CAM_FRONT/camera_info", "/cam/left/camera_info", "/cam/right/camera_info"]
    assert pair_calibrations(topics, calibs) == dict(zip(topics, calibs))
    assert camera_names_for(["/a/front/image", "/b/front/image"]) == {"/a/front/image": "a_front",
                                                                      "/b/front/image": "b_front"}


def test_grouping_tolerance_and_unpaired_images(tmp_path):
    frames = make_frames(5)
    del frames[2].cameras[1]  # FRONT_LEFT drops one image
    path = write_mcap(frames, tmp_path / "a.mcap", "protobuf")
    src = McapSource(path)
    got, bad = read_all(src)
    assert bad == [] and [g.timestamp_ns for g in got] == [f.timestamp_ns for i, f in enumerate(frames) if i != 2]
    st = src.describe()["units"]["a.mcap"]
    assert st["incomplete_frames_dropped"] == 1
    assert st["cameras"]["FRONT"]["unpaired"] == 1 and st["cameras"]["FRONT_LEFT"]["unpaired"] == 0
    # images 4 ms / 8 ms after FRONT: a 3 ms tolerance pairs nothing -> one clear bad record
    got, bad = read_all(McapSource(path, McapOptions(sync_tolerance_ms=3)))
    assert got == [] and len(bad) == 1 and "no complete multi-camera frame" in bad[0].reason


def test_bounded_pending_window(tmp_path):
    frames = make_frames(30, w=16, h=16)
    path = write_mcap(frames, tmp_path / "a.mcap", "protobuf", chunk_size=4096)
    src = McapSource(path, McapOptions(lookahead_s=0.15))
    got, bad = read_all(src)
    assert len(got) == 30 and bad == []
    assert src.describe()["units"]["a.mcap"]["max_pending_images"] <= 3 * 4  # ~2-3 frames, not 30


def test_no_world_frame_gives_identity_and_a_note(tmp_path):
    frames = make_frames(2)
    path = write_mcap(frames, tmp_path / "a.mcap", "json", world_frame="gnss_origin")
    src = McapSource(path)
    got, bad = read_all(src)
    assert bad == []
    np.testing.assert_allclose(got[0].T_world_ego, np.eye(4))
    assert all(c.T_world_ego is None for c in got[0].cameras)
    assert any("identity" in n for n in src.describe()["units"]["a.mcap"]["notes"])
    got, _ = read_all(McapSource(path, McapOptions(world_frame="gnss_origin")))  # named explicitly: used
    np.testing.assert_allclose(got[0].T_world_ego, frames[0].T_world_ego, atol=1e-9)


def test_vehicle_frame_option_and_flu_camera_axes(tmp_path):
    frames = make_frames(2)
    path = write_mcap(frames, tmp_path / "a.mcap", "protobuf", vehicle_frame="ego", camera_frame_suffix="_link")
    got, bad = read_all(McapSource(path, McapOptions(vehicle_frame="base_link")))  # named, but not in this tree
    assert got == [] and len(bad) == 3 and all("not connected" in b.reason for b in bad)
    assert all("--vehicle-frame" in b.reason for b in bad)
    got, bad = read_all(McapSource(path, McapOptions(vehicle_frame="ego", camera_axes="flu")))
    assert bad == []
    np.testing.assert_allclose(got[0].cameras[0].T_ego_cam, frames[0].cameras[0].T_ego_cam @ T_WAYMOCAM_CVCAM,
                               atol=1e-9)


def test_detect(tmp_path):
    path = write_mcap(make_frames(1), tmp_path / "a.mcap", "json")
    other = tmp_path / "noext"
    other.write_bytes(path.read_bytes())
    assert McapSource.detect(path) and McapSource.detect(other) and McapSource.detect(tmp_path)
    (tmp_path / "x.txt").write_text("hello")
    assert not McapSource.detect(tmp_path / "x.txt")


# ----------------------------------------------------------------------------------------- raw pixels


def test_raw_conversions():
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 200, 100, 50
    rgb[0, 0] = (1, 2, 3)
    want = rgb.tobytes()
    assert raw_to_rgb8(rgb[..., ::-1].tobytes(), 6, 4, "bgr8") == want
    bgra = np.concatenate([rgb[..., ::-1], np.full((4, 6, 1), 7, np.uint8)], axis=2)
    assert raw_to_rgb8(bgra.tobytes(), 6, 4, "bgra8") == want
    # row padding (step > width * channels)
    padded = np.zeros((4, 20), np.uint8)
    padded[:, :18] = rgb.reshape(4, 18)
    assert raw_to_rgb8(padded.tobytes(), 6, 4, "rgb8", step=20) == want
    mono16 = np.full((2, 3), 0x1234, ">u2")
    out = np.frombuffer(raw_to_rgb8(mono16.tobytes(), 3, 2, "mono16", bigendian=True), np.uint8)
    assert (out == 0x12).all()
    with pytest.raises(ValueError, match="needs"):
        raw_to_rgb8(b"\x00" * 10, 6, 4, "rgb8")
    with pytest.raises(ValueError, match="not supported"):
        raw_to_rgb8(b"\x00" * 10, 6, 4, "32FC1")


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_pattern_names(pattern):
    """A solid colour mosaicked in the named ROS pattern demosaics back to that colour."""
    colour = {"r": 200, "g": 120, "b": 40}
    h, w = 8, 8
    mosaic = np.zeros((h, w), np.uint8)
    for dy in range(2):
        for dx in range(2):
            mosaic[dy::2, dx::2] = colour[pattern[2 * dy + dx]]
    out = np.frombuffer(raw_to_rgb8(mosaic.tobytes(), w, h, f"bayer_{pattern}8"), np.uint8).reshape(h, w, 3)
    np.testing.assert_allclose(out[2:-2, 2:-2].reshape(-1, 3).mean(0), [200, 120, 40], atol=2)


@pytest.mark.parametrize("encoding", ["uyvy", "yuyv"])
def test_yuv422_layout(encoding):
    """No chroma (U = V = 128): grey pixels whose brightness follows each pixel's own Y sample."""
    y = np.array([[40, 80, 120, 160], [200, 220, 60, 100]], np.uint8)
    packed = np.full((2, 4, 2), 128, np.uint8)
    packed[..., 1 if encoding == "uyvy" else 0] = y
    out = np.frombuffer(raw_to_rgb8(packed.tobytes(), 4, 2, encoding), np.uint8).reshape(2, 4, 3).astype(int)
    assert np.abs(out[..., 0] - out[..., 2]).max() <= 2 and np.abs(out[..., 0] - out[..., 1]).max() <= 2
    assert (np.argsort(out[..., 1].ravel()) == np.argsort(y.ravel())).all()


def test_describe_is_json(tmp_path):
    """describe() (stored in the manifest) survives JSON unchanged and says what was read: the file, the
    frames, the world frame found, and per camera its topics, optical frame and image counts."""
    path = write_mcap(make_frames(1), tmp_path / "a.mcap", "ros2")
    src = McapSource(path)
    got, bad = read_all(src)
    assert len(got) == 1 and bad == []
    d = src.describe()
    assert json.loads(json.dumps(d)) == d  # only JSON types: no tuples, numpy scalars or paths
    assert d["format"] == "mcap" and d["path"] == str(path) and d["vehicle_frame"].startswith("auto: base_link")
    assert d["sync_tolerance_ms"] == 50.0 and d["camera_frames"].startswith("OpenCV optical frames")
    unit = d["units"]["a.mcap"]
    assert unit["scene"] == "a" and unit["frames"] == 1 and unit["world_frame"] == "map"
    assert unit["vehicle_frame"] == "base_link" and "base_link" in unit["vehicle_frame_rule"]
    assert unit["incomplete_frames_dropped"] == 0 and unit["frames_with_bad_transforms"] == 0
    assert sorted(unit["cameras"]) == sorted(CAMS)
    for name, cam in unit["cameras"].items():
        assert (cam["topic"], cam["calibration_topic"], cam["frame_id"]) == (
            f"/{name}/image", f"/{name}/camera_info", f"{name}_optical_frame")
        assert (cam["images"], cam["used"], cam["unpaired"], cam["in_rig"]) == (1, 1, 0, True)


def test_cli_style_options(tmp_path):
    """The options `tritool ingest` passes: cameras, scenes, camera_map (dict), vehicle_frame, tolerance_ms."""
    write_mcap(make_frames(2, scene="x"), tmp_path / "in" / "a.mcap", "protobuf")
    write_mcap(make_frames(2, scene="y"), tmp_path / "in" / "b.mcap", "protobuf")
    src = open_source(tmp_path / "in", "mcap", dict(cameras=["FRONT", "SIDE_LEFT"], scenes=["b"],
                                                    sync_tolerance_ms=9.0, vehicle_frame="base_link"))
    assert [u.id for u in src.units()] == ["b.mcap"] and src.sync_tolerance_ns == 9_000_000
    got, bad = read_all(src)
    assert bad == [] and [c.name for c in got[0].cameras] == ["FRONT", "SIDE_LEFT"]
    got, bad = read_all(McapSource(tmp_path / "in", McapOptions(cameras="FRONT,NOPE")))
    assert len(bad) == 1 and "NOPE" in bad[0].reason
    with pytest.raises(Exception, match="unknown scene"):
        McapSource(tmp_path / "in", McapOptions(scenes="zzz")).units()


def test_manifest_reports_every_unit_with_workers_and_after_resume(tmp_path):
    """The per-file statistics (images used/unpaired, dropped frames) reach the manifest through the part
    records: also for files read by pool workers, and for files a rerun skipped."""
    for k in range(3):
        write_mcap(make_frames(2 + k), tmp_path / "in" / f"drive{k}.mcap", "protobuf")
    m = ingest(open_source(tmp_path / "in", "mcap"), tmp_path / "out", IngestOptions(command="t", workers=2))
    assert {u: r["frames"] for u, r in m["source"]["units"].items()} == \
        {"drive0.mcap": 2, "drive1.mcap": 3, "drive2.mcap": 4}
    (tmp_path / "out" / "manifest.json").unlink()
    rerun = ingest(open_source(tmp_path / "in", "mcap"), tmp_path / "out", IngestOptions(command="t"))
    assert rerun["source"]["units"] == m["source"]["units"]


def test_calibration_reuse_key_ignores_only_the_stamp():
    """One validated calibration is reused while a camera's CameraCalibration repeats; any field that
    `_calibration` reads (frame id, size, model, K, D) makes a new key, the stamp does not."""
    from tritool.data.sources.mcap.source import _calibration_key

    base = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "cam_front", "width": 640, "height": 480,
            "distortion_model": "plumb_bob", "K": [500.0, 0, 320, 0, 500, 240, 0, 0, 1], "D": [0.1, 0, 0, 0, 0]}
    key = _calibration_key(base, "foxglove")
    assert _calibration_key(dict(base, timestamp={"sec": 2, "nsec": 5}), "foxglove") == key
    for field, value in [("frame_id", "cam_rear"), ("width", 641), ("height", 481), ("distortion_model", "none"),
                         ("K", [501.0, 0, 320, 0, 500, 240, 0, 0, 1]), ("D", [0.2, 0, 0, 0, 0])]:
        assert _calibration_key(dict(base, **{field: value}), "foxglove") != key, field


def test_stamp_fields_of_every_encoding():
    from types import SimpleNamespace

    from google.protobuf.timestamp_pb2 import Timestamp

    from tritool.data.sources.mcap.source import _stamp_ns

    assert _stamp_ns(Timestamp(seconds=1_700_000_000, nanos=250)) == 1_700_000_000_000_000_250
    assert _stamp_ns(SimpleNamespace(sec=3, nanosec=7)) == 3_000_000_007  # ROS 2 builtin_interfaces/Time
    assert _stamp_ns({"sec": 3, "nsec": 7}) == 3_000_000_007  # Foxglove JSON
    assert _stamp_ns({"sec": 3}) == 3_000_000_000  # nanoseconds left out
    assert _stamp_ns(None) == 0
