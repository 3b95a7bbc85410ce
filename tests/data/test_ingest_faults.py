"""Broken inputs through the ingest engine: one-line TritoolError naming the file (or a counted skip with
skip_bad=True), never another exception type, and no shard or manifest left behind."""

import random

import pytest

from tests.data.io_frames import make_frames
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.sources import open_source
from tritool.data.sources.waymo.tfrecord import scan_records, write_records
from tritool.data.sources.mcap.write import RawMessage, write_mcap
from tritool.synthetic.write_waymo_v1 import camera_id_map, frame_message, write_waymo_v1_tfrecord
from tritool.synthetic.write_waymo_v2 import write_waymo_v2
from tritool.errors import TritoolError


def assert_clean(out):
    if out.exists():
        assert not list(out.glob("*.arrow")), list(out.iterdir())
        assert not (out / "manifest.json").exists()
        assert not list(out.glob(".*.tmp"))


def fails(path, fmt, out, match, names=None, **opts):
    """Ingest must raise TritoolError (one line, naming `names` or the file, containing `match`)."""
    with pytest.raises(TritoolError) as ei:
        ingest(open_source(path, fmt, opts), out, IngestOptions(command="t"))
    msg = str(ei.value)
    assert "\n" not in msg
    assert str(names or path) in msg, msg
    assert match in msg, msg
    assert_clean(out)
    return msg


def skips(path, fmt, out, n_skipped, match, **opts):
    m = ingest(open_source(path, fmt, opts), out, IngestOptions(skip_bad=True, command="t"))
    assert len(m["skipped"]) == n_skipped, m["skipped"]
    assert any(match in s["reason"] for s in m["skipped"]), m["skipped"]
    return m


# -------------------------------------------------------------------------------------------- MCAP


def test_truncated_mcap(tmp_path):
    path = write_mcap(make_frames(6), tmp_path / "log.mcap", "protobuf", chunk_size=2048)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    fails(path, "mcap", tmp_path / "o1", "truncated or corrupt")
    m = skips(path, "mcap", tmp_path / "o2", 1, "truncated or corrupt")
    assert 1 <= m["totals"]["frames"] < 6  # the frames before the cut are kept


def test_mcap_calibration_message_missing_required_field(tmp_path):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from mcap_protobuf.schema import build_file_descriptor_set

    frames = make_frames(3)
    msg = CameraCalibration(frame_id="FRONT_optical_frame", width=32, height=24)  # no K
    msg.timestamp.seconds = 1
    bad = RawMessage("/FRONT/camera_info", "foxglove.CameraCalibration", "protobuf",
                     build_file_descriptor_set(CameraCalibration).SerializeToString(), "protobuf",
                     msg.SerializeToString(), frames[1].timestamp_ns)
    path = write_mcap(frames, tmp_path / "log.mcap", "protobuf", extra_messages=[bad])
    fails(path, "mcap", tmp_path / "o1", "K has 0 values")
    m = skips(path, "mcap", tmp_path / "o2", 1, "K has 0 values")
    assert m["totals"]["frames"] == 3


def test_mcap_camera_without_calibration(tmp_path):
    path = write_mcap(make_frames(3), tmp_path / "log.mcap", "ros2", omit_calibration={"SIDE_LEFT"})
    fails(path, "mcap", tmp_path / "o1", "camera SIDE_LEFT has no calibration")
    m = skips(path, "mcap", tmp_path / "o2", 1, "no calibration")
    assert m["totals"]["frames"] == 3 and sorted(c["name"] for c in m["rig"]) == ["FRONT", "FRONT_LEFT"]


def test_mcap_frame_id_missing_from_tf_tree(tmp_path):
    path = write_mcap(make_frames(3), tmp_path / "log.mcap", "json", omit_tf={"FRONT_LEFT"})
    fails(path, "mcap", tmp_path / "o1", "'FRONT_LEFT_optical_frame' is not connected to 'base_link'")
    m = skips(path, "mcap", tmp_path / "o2", 1, "TF tree")
    assert len(m["rig"]) == 2


def test_mcap_topic_with_unknown_schema(tmp_path):
    frames = make_frames(2)
    weird = RawMessage("/cam/weird", "acme.FancyImage", "protobuf", b"\x00garbage", "protobuf", b"\x01\x02",
                       frames[0].timestamp_ns)
    path = write_mcap(frames, tmp_path / "log.mcap", "protobuf", extra_messages=[weird])
    m = ingest(open_source(path, "mcap"), tmp_path / "o0", IngestOptions(command="t"))  # auto: ignored
    assert m["totals"]["frames"] == 2
    assert m["source"]["units"]["log.mcap"]["ignored_topics"] == {"/cam/weird": "acme.FancyImage"}
    # named as a camera: refused
    fails(path, "mcap", tmp_path / "o1", "not an image schema we read",
          camera_map={"/FRONT/image": "FRONT", "/cam/weird": "WEIRD"})
    m = skips(path, "mcap", tmp_path / "o2", 1, "acme.FancyImage", camera_map={"/FRONT/image": "F", "/cam/weird": "W"})
    assert [c["name"] for c in m["rig"]] == ["F"]


def test_mcap_image_schema_in_unsupported_encoding(tmp_path):
    frames = make_frames(2)
    cbor = RawMessage("/cam/cbor/image", "foxglove.CompressedImage", "jsonschema", b"{}", "cbor", b"\xa0",
                      frames[0].timestamp_ns)
    path = write_mcap(frames, tmp_path / "log.mcap", "json", extra_messages=[cbor])
    fails(path, "mcap", tmp_path / "o1", "message encoding 'cbor' not supported")
    skips(path, "mcap", tmp_path / "o2", 1, "cbor")


def test_not_an_mcap(tmp_path):
    p = tmp_path / "junk.mcap"
    p.write_bytes(b"hello, not a log at all")
    fails(p, "mcap", tmp_path / "o1", "not an MCAP file")


# ------------------------------------------------------------------------------------------ Waymo


def test_tfrecord_bad_crc(tmp_path):
    path = write_waymo_v1_tfrecord(make_frames(3), tmp_path / "seg.tfrecord")
    recs = list(scan_records(path))
    data = bytearray(path.read_bytes())
    data[recs[1][1] + 12 + 100] ^= 0x40  # inside record 1's payload
    path.write_bytes(bytes(data))
    msg = fails(path, "waymo-v1", tmp_path / "o1", "bad TFRecord data CRC")
    assert "record 1" in msg
    m = skips(path, "waymo-v1", tmp_path / "o2", 1, "CRC")
    assert m["totals"]["frames"] == 2


def _frames_as_messages(frames):
    ids = camera_id_map(frames)
    return [frame_message(f, ids) for f in frames]


def test_waymo_frame_missing_required_field(tmp_path):
    msgs = _frames_as_messages(make_frames(3))
    msgs[2].ClearField("pose")
    path = tmp_path / "seg.tfrecord"
    write_records(path, [m.SerializeToString() for m in msgs])
    fails(path, "waymo-v1", tmp_path / "o1", "missing required field(s) ['pose']")
    m = skips(path, "waymo-v1", tmp_path / "o2", 1, "pose")
    assert m["totals"]["frames"] == 2


def test_waymo_camera_without_calibration(tmp_path):
    msgs = _frames_as_messages(make_frames(2))
    for m in msgs:
        del m.context.camera_calibrations[1]  # FRONT_LEFT
    path = tmp_path / "seg.tfrecord"
    write_records(path, [m.SerializeToString() for m in msgs])
    fails(path, "waymo-v1", tmp_path / "o1", "no camera_calibration")
    m = skips(path, "waymo-v1", tmp_path / "o2", 1, "calibration")
    assert sorted(c["name"] for c in m["rig"]) == ["FRONT", "SIDE_LEFT"]


def test_waymo_v2_corrupt_and_missing_calibration(tmp_path):
    write_waymo_v2(make_frames(2), tmp_path / "v2")
    cal = tmp_path / "v2" / "camera_calibration" / "scene-a.parquet"
    cal.write_bytes(cal.read_bytes()[:-20])
    fails(tmp_path / "v2", "waymo-v2", tmp_path / "o1", "Parquet", names=cal)
    cal.unlink()
    fails(tmp_path / "v2", "waymo-v2", tmp_path / "o2", "no camera_calibration")


# ------------------------------------------------------------------------------------------- fuzz


def _fuzz_inputs(tmp_path):
    frames = make_frames(3, w=16, h=16)
    mcap = write_mcap(frames, tmp_path / "src.mcap", "protobuf", chunk_size=1500).read_bytes()
    ros2 = write_mcap(frames, tmp_path / "src2.mcap", "ros2", compression="lz4").read_bytes()
    tfr = write_waymo_v1_tfrecord(frames, tmp_path / "src.tfrecord").read_bytes()
    return [("mcap", ".mcap", mcap), ("mcap", ".mcap", ros2), ("waymo-v1", ".tfrecord", tfr)]


def test_fuzz_flipped_bytes(tmp_path):
    rng = random.Random(1234)
    inputs = _fuzz_inputs(tmp_path)
    outcomes = {"ok": 0, "error": 0}
    for case in range(30):
        fmt, suffix, data = inputs[case % 3]
        buf = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
        path = tmp_path / f"case{case}{suffix}"
        path.write_bytes(bytes(buf))
        out = tmp_path / f"out{case}"
        skip_bad = case % 2 == 1
        try:
            m = ingest(open_source(path, fmt), out, IngestOptions(skip_bad=skip_bad, command="t"))
        except TritoolError as e:
            assert "\n" not in str(e)
            assert str(path) in str(e) or path.name in str(e), str(e)
            assert_clean(out)
            outcomes["error"] += 1
        else:
            assert (out / "manifest.json").exists()
            assert all((out / s["file"]).exists() for s in m["shards"])
            assert len(list(out.glob("*.arrow"))) == len(m["shards"]) and not list(out.glob(".*.tmp"))
            outcomes["ok"] += 1
    assert outcomes["error"] > 0  # the flips do hit structure


def test_fuzz_waymo_v2_parquet(tmp_path):
    import shutil

    write_waymo_v2(make_frames(3, w=16, h=16), tmp_path / "src")
    files = sorted(p.relative_to(tmp_path / "src") for p in (tmp_path / "src").rglob("*.parquet"))
    rng = random.Random(99)
    for case in range(9):
        d = tmp_path / f"c{case}"
        shutil.copytree(tmp_path / "src", d)
        f = d / files[case % 3]
        buf = bytearray(f.read_bytes())
        for _ in range(rng.randint(1, 4)):
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
        f.write_bytes(bytes(buf))
        out = tmp_path / f"out{case}"
        try:
            ingest(open_source(d, "waymo-v2"), out, IngestOptions(skip_bad=case % 2 == 1, command="t"))
        except TritoolError as e:
            assert "\n" not in str(e)
            assert_clean(out)
        else:
            assert (out / "manifest.json").exists()
