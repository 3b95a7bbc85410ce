"""eval-recon --mcap: read back with the mcap reader (topics, counts, stamps, calibration, TF, the pixels scored,
metadata) and ingested again (exactly the evaluated cameras, their calibration and poses)."""

from __future__ import annotations

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from typer.testing import CliRunner

from tests.view.conftest import CAMS, COLOURS, EVAL_HW, FRAMES, H, W
from tritool.cli.app import app
from tritool.data.dataset import frame_inputs
from tritool.data.frame_shards import ShardSet
from tritool.geometry.camera import resize_intrinsics
from tritool.geometry.se3 import T_from_quat_xyzw, invert_T

runner = CliRunner()


def _messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        msgs = [(ch.topic, m.log_time, msg) for _, ch, m, msg in reader.iter_decoded_messages()]
        meta = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
    return summary, msgs, meta


def test_topics_counts_stamps_and_metadata(evaluated, colour_shards):
    path, metrics, output = evaluated
    summary, msgs, meta = _messages(path)
    cams = list(CAMS)
    topics = {c.topic: c for c in summary.channels.values()}
    want = {"/tf", "/tf_static"} | {f"/{c}/{k}" for c in cams for k in ("image", "recon", "error", "camera_info")}
    assert set(topics) == want
    counts = {t: 0 for t in want}
    for t, _, _ in msgs:
        counts[t] += 1
    assert all(counts[f"/{c}/{k}"] == FRAMES for c in cams for k in ("image", "recon", "error", "camera_info"))
    assert counts["/tf_static"] == 1
    # recon / error say what they were made from; images and calibrations do not
    assert topics["/FRONT/recon"].metadata == {"tritool.derived_from": "/FRONT/image", "tritool.kind": "recon"}
    assert topics["/SIDE_LEFT/error"].metadata["tritool.derived_from"] == "/SIDE_LEFT/image"
    assert topics["/FRONT/image"].metadata == {}
    # every image at its camera's own stamp, log time = stamp
    ds = ShardSet(colour_shards)
    frames = [ds.read_frame(r) for r in ds.refs(scenes=["c"])]
    stamps = {c.name: sorted(fr.camera(c.name).timestamp_ns for fr in frames) for c in frames[0].cameras}
    for cam in cams:
        for kind in ("image", "recon", "error"):
            got = sorted(lt for t, lt, m in msgs if t == f"/{cam}/{kind}")
            assert got == stamps[cam]
            assert all(m.timestamp.seconds * 10**9 + m.timestamp.nanos == lt
                       for t, lt, m in msgs if t == f"/{cam}/{kind}")
    # one rendering per frame: the largest camera set (all) at its largest size (16x24)
    m = meta["tritool.eval-recon"]
    assert m["rendering"] == "cameras all at 16x24" and m["frames"] == str(FRAMES) and m["split"] == "heldout"
    assert m["checkpoint_sha256"] == metrics["checkpoint_sha256"] and m["cameras"] == ",".join(cams)
    assert "mcap: 3 frames, cameras FRONT, FRONT_LEFT, SIDE_LEFT (set all at 16x24)" in output


def test_images_are_the_pixels_scored_and_calibration_is_their_pinhole(evaluated, colour_shards):
    path, metrics, _ = evaluated
    _, msgs, _ = _messages(path)
    ds = ShardSet(colour_shards)
    ref = ds.refs(scenes=["c"])[1]
    frame = ds.read_frame(ref)
    item = frame_inputs(frame, list(CAMS), EVAL_HW)
    for k, cam in enumerate(CAMS):
        c = frame.camera(cam)
        by = {t: m for t, lt, m in msgs if lt == c.timestamp_ns}
        img = cv2.cvtColor(cv2.imdecode(np.frombuffer(by[f"/{cam}/image"].data, np.uint8), cv2.IMREAD_COLOR),
                           cv2.COLOR_BGR2RGB)
        assert by[f"/{cam}/image"].format == "png" and img.shape == (*EVAL_HW, 3)
        want = np.round(item["images"][k].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        np.testing.assert_array_equal(img, want)  # lossless: what the metrics compared
        if cam != "FRONT_LEFT":  # undistorted cameras: solid colour (JPEG +-3); FRONT_LEFT has black borders
            assert np.abs(img.astype(int) - COLOURS[cam]).max() <= 4
        cal = by[f"/{cam}/camera_info"]
        assert (cal.width, cal.height) == (EVAL_HW[1], EVAL_HW[0]) and cal.frame_id == f"{cam}_optical_frame"
        np.testing.assert_allclose(np.array(cal.K).reshape(3, 3), resize_intrinsics(c.K, (H, W), EVAL_HW), atol=1e-5)
        assert cal.distortion_model == "none" and list(cal.D) == []  # undistorted: the pinhole is true
        # error = 4 |image - recon|, from the same pixels
        rec = cv2.cvtColor(cv2.imdecode(np.frombuffer(by[f"/{cam}/recon"].data, np.uint8), cv2.IMREAD_COLOR),
                           cv2.COLOR_BGR2RGB).astype(float)
        err = cv2.cvtColor(cv2.imdecode(np.frombuffer(by[f"/{cam}/error"].data, np.uint8), cv2.IMREAD_COLOR),
                           cv2.COLOR_BGR2RGB).astype(float)
        assert np.abs(err - np.clip(4 * np.abs(img - rec), 0, 255)).max() <= 4 * 0.5 + 1  # recon rounded to u8
        # the ego pose at the image's stamp: the camera's own (motion compensation on in the run)
        tf = next(m for t, lt, m in msgs if t == "/tf" and lt == c.timestamp_ns)
        T = T_from_quat_xyzw([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w],
                             [tf.translation.x, tf.translation.y, tf.translation.z])
        np.testing.assert_allclose(T, c.T_world_ego, atol=1e-5)
        assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "base_link")
    static = next(m for t, _, m in msgs if t == "/tf_static")
    edges = {s.child_frame_id: s for s in static.transforms}
    s = edges["FRONT_LEFT_optical_frame"]
    T = T_from_quat_xyzw([s.rotation.x, s.rotation.y, s.rotation.z, s.rotation.w],
                         [s.translation.x, s.translation.y, s.translation.z])
    np.testing.assert_allclose(T, frame.camera("FRONT_LEFT").T_ego_cam, atol=1e-9)
    assert s.parent_frame_id == "base_link"
    # the pose of the camera in the world is the one the model rendered from
    T_world_cam = frame.T_world_ego @ item["T_ego_cam"][1].double().numpy()
    np.testing.assert_allclose(T_world_cam, frame.camera("FRONT_LEFT").T_world_ego @ T, atol=1e-5)
    assert np.abs(invert_T(T_world_cam)[:3, 3]).max() > 0  # a real pose, not identity


def test_ingest_of_the_mcap_yields_exactly_the_evaluated_cameras(evaluated, colour_shards, tmp_path):
    path, _, _ = evaluated
    res = runner.invoke(app, ["ingest", str(path), "--out", str(tmp_path / "again")])
    assert res.exit_code == 0, res.output
    back = ShardSet(tmp_path / "again")
    assert back.camera_names == list(CAMS)
    ignored = back.manifest["source"]["units"]["eval.mcap"]["ignored_topics"]
    assert set(ignored) == {f"/{c}/{k}" for c in CAMS for k in ("recon", "error")}
    frames = list(back.iter_frames())
    orig = ShardSet(colour_shards)
    want = [orig.read_frame(r) for r in orig.refs(scenes=["c"])]
    assert len(frames) == FRAMES
    for got, w in zip(frames, want):
        for c in got.cameras:
            wc = w.camera(c.name)
            assert c.timestamp_ns == wc.timestamp_ns and (c.height, c.width) == EVAL_HW and c.image_format == "png"
            np.testing.assert_allclose(c.K, resize_intrinsics(wc.K, (H, W), EVAL_HW), atol=1e-5)
            np.testing.assert_allclose(c.T_ego_cam, wc.T_ego_cam, atol=1e-6)
            np.testing.assert_allclose(c.T_world_ego, wc.T_world_ego, atol=1e-5)


def test_mcap_refused_before_work_and_nothing_left_on_failure(colour_shards, colour_run, tmp_path):
    (tmp_path / "d.mcap").mkdir()
    res = runner.invoke(app, ["eval-recon", str(colour_run), "--data", str(colour_shards), "--mcap",
                              str(tmp_path / "d.mcap"), "--out", str(tmp_path / "e")])
    assert res.exit_code == 2 and "--mcap is an existing folder" in res.output and not (tmp_path / "e").exists()
    res = runner.invoke(app, ["eval-recon", str(colour_run), "--data", str(colour_shards), "--cams", "NOPE",
                              "--mcap", str(tmp_path / "x.mcap"), "--out", str(tmp_path / "e2")])
    assert res.exit_code == 2 and "unknown camera" in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.mcap"]  # no x.mcap, no temporary file
