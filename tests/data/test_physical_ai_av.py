"""--format physical-ai-av on a synthetic 7-camera clip in the dataset's layout (tritool/synthetic/
write_physical_ai_av.py): the devkit reads the fixture (so it is in the devkit's layout), ingest gives the
calibrations, timestamps and poses the generator used, end to end through fit / eval-recon / export-tokens,
and bad inputs are one line or --skip-bad records."""

import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.engine_fixtures import TINY
from tritool.cli.app import app
from tritool.data.images import decode_rgb
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.data.sources import open_source
from tritool.data.sources.physical_ai_av.source import frame_times, nearest_frames
from tritool.data.video import VideoFrames
from tritool.errors import TritoolError
from tritool.geometry.camera import ftheta_pinhole_K
from tritool.geometry.se3 import invert_T
from tritool.synthetic.scene import make_scene
from tritool.synthetic.write_physical_ai_av import PAI_RIG, camera_timestamps, write_physical_ai_av

runner = CliRunner()
HW = (36, 64)
CLIPS = (("clip-a", 0), ("clip-b", 1))
DURATION_S = 0.25  # 8 video frames per camera; frames at 10 Hz: 0.044, 0.144, 0.244 s -> 2 (cameras end ~0.27 s)


@pytest.fixture(scope="module")
def pai(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pai") / "PhysicalAI-AV"
    write_physical_ai_av(root, clips=CLIPS, duration_s=DURATION_S, image_hw=HW)
    return root


def _copy(pai: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(pai, dst)
    return dst


def _rewrite_member(zpath: Path, member: str, data: bytes | None) -> None:
    """Replace (or, with None, remove) one member of a zip."""
    with zipfile.ZipFile(zpath) as zf:
        items = [(i, zf.read(i)) for i in zf.infolist()]
    with zipfile.ZipFile(zpath, "w") as zf:
        for info, old in items:
            if info.filename == member:
                if data is None:
                    continue
                old = data
            zf.writestr(info, old)


def _ingest(root, out, skip_bad=False, **options):
    return ingest(open_source(root, "physical-ai-av", options), out, IngestOptions(command="t", skip_bad=skip_bad))


# ------------------------------------------------------------------------------------------ the layout


def test_the_devkit_reads_the_fixture(pai):
    """NVIDIA's devkit's own readers on our copy: features.csv templates, calibration rows, egomotion, and its
    SeekVideoReader decodes the frame our reader decodes."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import io

    import pandas as pd
    from physical_ai_av import calibration, egomotion, video
    from physical_ai_av.dataset import Features

    feats = pd.read_csv(pai / "features.csv", index_col="feature")
    feats["clip_files_in_zip"] = feats["clip_files_in_zip"].map(json.loads, na_action="ignore")
    features = Features(feats)
    cam = "camera_front_wide_120fov"
    assert features.CAMERA.ALL == {c.name for c in PAI_RIG}
    chunk = int(pd.read_parquet(pai / "clip_index.parquet").at["clip-b", "chunk"])
    zpath = pai / features.get_chunk_feature_filename(chunk, cam)
    members = features.get_clip_files_in_zip("clip-b", cam)
    intr = pd.read_parquet(pai / features.get_chunk_feature_filename(chunk, "camera_intrinsics")).loc["clip-b"]
    models = calibration.CameraIntrinsics.from_intrinsics_df(intr).camera_models
    assert set(models) == {c.name for c in PAI_RIG} and models[cam].width == HW[1]
    extr = pd.read_parquet(pai / features.get_chunk_feature_filename(chunk, "sensor_extrinsics")).loc["clip-b"]
    pose = calibration.SensorExtrinsics.from_extrinsics_df(extr).sensor_poses[cam]
    np.testing.assert_allclose(pose.as_matrix(), PAI_RIG[0].T_ego_cam, atol=1e-12)
    with zipfile.ZipFile(pai / features.get_chunk_feature_filename(chunk, "egomotion")) as zf:
        ego_df = pd.read_parquet(io.BytesIO(zf.read(features.get_clip_files_in_zip("clip-b", "egomotion")["egomotion"])))
    interp = egomotion.EgomotionState.from_egomotion_df(ego_df).create_interpolator(ego_df["timestamp"].to_numpy())
    assert interp(np.array([50_000])).pose.as_matrix().shape == (1, 4, 4)
    with zipfile.ZipFile(zpath) as zf:
        ts = pd.read_parquet(io.BytesIO(zf.read(members["frame_timestamps"])))["timestamp"].to_numpy()
        reader = video.SeekVideoReader(io.BytesIO(zf.read(members["video"])), ts)
        theirs, their_ts = reader.decode_images_from_timestamps(np.array([ts[5]]))
        with VideoFrames(zf.open(members["video"])) as v:
            _, ours = next(v.frames([5]))
    assert their_ts[0] == ts[5]
    np.testing.assert_array_equal(theirs[0], ours)


def test_frame_times_and_nearest_frames_by_hand():
    np.testing.assert_array_equal(frame_times(44_000, 270_000, 10.0), [44_000, 144_000, 244_000])
    np.testing.assert_array_equal(frame_times(0, 99_999, 10.0), [0])
    np.testing.assert_array_equal(frame_times(0, 100_000, 3.0), [0])  # 333,333 us steps
    ts = np.array([0, 33_333, 66_667, 100_000])
    # 16_666 is nearer 0 than 33_333 (by 1 us); 50_000 is a tie -> the earlier frame; 130_000 is 30 ms away
    np.testing.assert_array_equal(nearest_frames(ts, np.array([16_666, 50_000, 90_000, 130_000]), 20_000),
                                  [0, 1, 3, -1])


# ------------------------------------------------------------------------------------------ ingest


@pytest.fixture(scope="module")
def shards(pai, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pai-shards")
    res = runner.invoke(app, ["ingest", str(pai), "--format", "physical-ai-av", "--out", str(out), "--rate", "10",
                              "--val-scenes", "clip-b"])
    assert res.exit_code == 0, res.output
    return out


def test_calibration_timestamps_and_poses_are_the_generators(pai, shards):
    from tritool.synthetic.write_physical_ai_av import lens_for

    ss = ShardSet(shards)
    frames = list(ss.iter_frames())
    assert [(f.scene, f.frame_index, f.timestamp_ns) for f in frames] == [
        (c, k, (44_000 + 100_000 * k) * 1000) for c, _ in CLIPS for k in range(3)]
    rig = {c.name: c for c in PAI_RIG}
    for f in frames:
        scene = make_scene(dict(CLIPS)[f.scene], f.scene)
        T_anchor_world = invert_T(scene.trajectory.T_world_ego_at_ns(scene.base_timestamp_ns))

        def truth(t_ns):  # anchor = the rig at clip time 0 (the first egomotion sample)
            return T_anchor_world @ scene.trajectory.T_world_ego_at_ns(scene.base_timestamp_ns + t_ns)

        np.testing.assert_allclose(f.T_world_ego, truth(f.timestamp_ns), atol=1e-4)
        assert [c.name for c in f.cameras][:1] == ["camera_front_wide_120fov"]
        for c in f.cameras:
            spec, lens = rig[c.name], lens_for(rig[c.name], HW)
            ts = camera_timestamps(spec, int(DURATION_S * 1e6))
            i = int(np.argmin(np.abs(ts * 1000 - f.timestamp_ns)))
            assert c.timestamp_ns == ts[i] * 1000  # the nearest frame to the frame time
            # the dataset's cx, cy are NVIDIA's (pixel centres at +0.5): tritool's principal point is 0.5 less
            np.testing.assert_allclose(c.K, ftheta_pinhole_K(lens.cx - 0.5, lens.cy - 0.5, lens.fw_poly, HW[1], HW[0]),
                                       rtol=1e-12)
            assert c.distortion_model == "ftheta"
            np.testing.assert_allclose(c.distortion, [*lens.fw_poly, *lens.bw_poly], rtol=1e-12)
            np.testing.assert_allclose(c.T_ego_cam, spec.T_ego_cam, atol=1e-12)
            np.testing.assert_allclose(c.T_world_ego, truth(c.timestamp_ns), atol=1e-4)
            extra = json.loads(c.extra_json)["physical_ai_av"]
            assert extra["video_frame"] == i and extra["jpeg_quality"] == 95
            assert extra["stored_as"] == "JPEG re-encode of the decoded video frame"
            assert c.image_format == "jpeg" and decode_rgb(c.image_bytes, "jpeg").shape == HW + (3,)
    assert ss.manifest["source"]["jpeg_quality"] == 95 and ss.manifest["source"]["rate_hz"] == 10.0


def _decoded(pai, clip, cam, indices):
    zpath = pai / "camera" / cam / f"{cam}.chunk_0000.zip"
    with zipfile.ZipFile(zpath) as zf, VideoFrames(zf.open(f"{clip}.{cam}.mp4")) as v:
        return dict(v.frames(indices))


def test_stored_image_is_the_decoded_frame_at_its_timestamp(pai, shards):
    """The JPEG in the shard is the video frame of its timestamp: mean error 2.5 levels (q95 on a 36x64 image of
    fine texture, 4:2:0), against 4.6-4.7 from the neighbouring frames (the scene moves)."""
    frame = next(f for f in ShardSet(shards).iter_frames() if f.scene == "clip-a" and f.frame_index == 1)
    cam = frame.camera("camera_front_wide_120fov")
    i = json.loads(cam.extra_json)["physical_ai_av"]["video_frame"]
    decoded = _decoded(pai, "clip-a", cam.name, [i - 1, i, i + 1])
    stored = decode_rgb(cam.image_bytes, "jpeg").astype(np.float64)
    err = {k: np.abs(stored - img).mean() for k, img in decoded.items()}
    assert err[i] < 3.0 and err[i] < 0.7 * min(err[i - 1], err[i + 1])


def test_raw_storage_keeps_the_decoded_pixels(pai, tmp_path):
    """image_storage=raw: the shard holds exactly the decoded frame of the image's timestamp."""
    _ingest(pai, tmp_path, scenes=["clip-a"], image_storage="raw")
    for frame in ShardSet(tmp_path).iter_frames():
        for cam in frame.cameras[::3]:
            assert cam.image_format == "raw:rgb8" and len(cam.image_bytes) == HW[0] * HW[1] * 3
            extra = json.loads(cam.extra_json)["physical_ai_av"]
            assert "jpeg_quality" not in extra and extra["stored_as"] == "raw RGB of the decoded video frame"
            i = extra["video_frame"]
            near = [k for k in (i - 1, i, i + 1) if 0 <= k < 8]
            decoded = _decoded(pai, "clip-a", cam.name, near)
            stored = np.frombuffer(cam.image_bytes, np.uint8).reshape(HW + (3,))
            np.testing.assert_array_equal(stored, decoded[i])
            assert all(not np.array_equal(stored, decoded[k]) for k in near if k != i)


def test_end_to_end_fit_eval_export(shards, tmp_path):
    run = tmp_path / "run"
    sets = [a for s in TINY for a in ("--set", s)]
    res = runner.invoke(app, ["fit", "--data", str(shards), "--out", str(run), "--steps", "2", "--workers", "0", *sets])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--cams", "all", "--out", str(tmp_path / "e")])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert m["scenes"] == ["clip-b"] and m["frames"] == 3 and m["train_scenes"] == ["clip-a"]
    res = runner.invoke(app, ["export-tokens", str(run), "--data", str(shards), "--out", str(tmp_path / "t"),
                              "--patch", "4,4,2"])
    assert res.exit_code == 0, res.output
    tm = json.loads((tmp_path / "t" / "tokens_manifest.json").read_text())
    assert sorted(s["name"] for s in tm["scenes"]) == ["clip-a", "clip-b"]


# ------------------------------------------------------------------------------------------ bad input


def _one_line(e) -> str:
    line = e.value.one_line()
    assert "\n" not in line
    return line


def test_corrupt_and_truncated_video_are_one_line(pai, tmp_path):
    cam = "camera_rear_left_70fov"
    zpath = lambda root: root / "camera" / cam / f"{cam}.chunk_0000.zip"  # noqa: E731
    member = f"clip-a.{cam}.mp4"
    bad = _copy(pai, tmp_path / "g")
    _rewrite_member(zpath(bad), member, b"\x00garbage" * 500)
    with pytest.raises(TritoolError, match="cannot open video") as e:
        _ingest(bad, tmp_path / "o1", scenes=["clip-a"])
    assert f"{zpath(bad)}!{member}" in _one_line(e)
    cut = _copy(pai, tmp_path / "c")
    data = zipfile.ZipFile(zpath(pai)).read(member)
    _rewrite_member(zpath(cut), member, data[: len(data) * 2 // 3])
    with pytest.raises(TritoolError, match=r"corrupt \(truncated file\?\)") as e:
        _ingest(cut, tmp_path / "o2", scenes=["clip-a"])
    assert member in _one_line(e)
    assert not (tmp_path / "o2" / "manifest.json").exists()


def test_missing_timestamps_and_a_count_mismatch(pai, tmp_path):
    cam = "camera_front_tele_30fov"
    root = _copy(pai, tmp_path / "m")
    z = root / "camera" / cam / f"{cam}.chunk_0000.zip"
    _rewrite_member(z, f"clip-a.{cam}.timestamps.parquet", None)
    with pytest.raises(TritoolError, match=f"clip clip-a has no {cam} frame timestamps") as e:
        _ingest(root, tmp_path / "o1")
    assert str(z) in _one_line(e)
    # --skip-bad: the clip is skipped and reported, the other one ingested
    m = _ingest(root, tmp_path / "o2", skip_bad=True)
    assert [s["name"] for s in m["scenes"]] == ["clip-b"] and len(m["skipped"]) == 1
    assert "frame timestamps" in m["skipped"][0]["reason"]
    # a timestamps table one row short of its video
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    ts = camera_timestamps(PAI_RIG[1], int(DURATION_S * 1e6))[:-1]
    pq.write_table(pa.table({"timestamp": ts}), buf)
    root = _copy(pai, tmp_path / "n")
    _rewrite_member(root / "camera" / cam / f"{cam}.chunk_0000.zip", f"clip-a.{cam}.timestamps.parquet", buf.getvalue())
    with pytest.raises(TritoolError, match=f"video has 8 frames, its timestamps 7"):
        _ingest(root, tmp_path / "o3")


def test_a_camera_missing_from_a_clip(pai, tmp_path):
    cam = "camera_rear_tele_30fov"
    root = _copy(pai, tmp_path / "m")
    _rewrite_member(root / "camera" / cam / f"{cam}.chunk_0000.zip", f"clip-b.{cam}.mp4", None)
    with pytest.raises(TritoolError, match=f"clip clip-b has no {cam} video"):
        _ingest(root, tmp_path / "o1")
    m = _ingest(root, tmp_path / "o2", skip_bad=True)
    assert [s["name"] for s in m["scenes"]] == ["clip-a"] and "clip-b" in m["skipped"][0]["reason"]
    # --cameras without it reads both clips
    m = _ingest(root, tmp_path / "o3", cameras=[c.name for c in PAI_RIG if c.name != cam])
    assert [s["name"] for s in m["scenes"]] == ["clip-a", "clip-b"] and len(m["rig"]) == 6
    # the whole chunk zip gone: the same, for every clip
    (root / "camera" / cam / f"{cam}.chunk_0000.zip").unlink()
    with pytest.raises(TritoolError, match=f"clip clip-a has no {cam} video: the chunk zip is missing"):
        _ingest(root, tmp_path / "o4")


def test_nan_poses_are_bad_records(pai, tmp_path):
    """NaN in the egomotion rows around t = 144 ms: that frame (and every image whose pose needs those rows)
    is refused in one line, or skipped under --skip-bad; the other frames keep their poses."""
    import io

    import pyarrow.parquet as pq

    root = _copy(pai, tmp_path / "e")
    z = root / "labels" / "egomotion" / "egomotion.chunk_0000.zip"
    member = "clip-a.egomotion.parquet"
    t = pq.read_table(io.BytesIO(zipfile.ZipFile(z).read(member))).to_pydict()
    for i, ts in enumerate(t["timestamp"]):
        if 120_000 <= ts <= 180_000:
            t["x"][i] = float("nan")
    buf = io.BytesIO()
    import pyarrow as pa

    pq.write_table(pa.table(t), buf)
    _rewrite_member(z, member, buf.getvalue())
    with pytest.raises(TritoolError, match="has NaN/inf values") as e:
        _ingest(root, tmp_path / "o1", scenes=["clip-a"])
    assert member in _one_line(e) and "t=144000 us" in _one_line(e)
    m = _ingest(root, tmp_path / "o2", scenes=["clip-a"], skip_bad=True)
    assert m["scenes"][0]["frames"] == 2 and len(m["skipped"]) == 1 and "t=144000 us" in m["skipped"][0]["where"]


def test_decoded_frames_obey_the_pixel_limit(pai, tmp_path):
    res = runner.invoke(app, ["ingest", str(pai), "--format", "physical-ai-av", "--out", str(tmp_path / "o"),
                              "--max-image-pixels", "1000"])
    assert res.exit_code != 0
    assert "video stream is 64x36" in res.output and "over the limit of 0.001 MP" in res.output
    assert not (tmp_path / "o" / "manifest.json").exists()


def test_unsafe_templates_and_options_are_refused(pai, tmp_path):
    root = _copy(pai, tmp_path / "t")
    text = (root / "features.csv").read_text().replace("camera/camera_front_wide_120fov/", "../../etc/", 1)
    (root / "features.csv").write_text(text)
    with pytest.raises(TritoolError, match="not a relative path inside the dataset"):
        _ingest(root, tmp_path / "o1")
    text = (pai / "features.csv").read_text().replace("{clip_id}.egomotion", "{clip_id.__class__}.egomotion", 1)
    (root / "features.csv").write_text(text)
    with pytest.raises(TritoolError, match=r"uses \['clip_id.__class__'\]"):
        _ingest(root, tmp_path / "o2")
    for bad, match in (({"rate_hz": 0}, "--rate must be positive"), ({"jpeg_quality": 101}, "must be 1-100"),
                       ({"image_storage": "png"}, "must be one of jpeg, raw"), ({"cameras": ["cam_x"]}, "unknown camera"),
                       ({"scenes": ["clip-z"]}, "unknown clip")):
        with pytest.raises(TritoolError, match=match):
            open_source(pai, "physical-ai-av", bad)
