"""The ingest hot paths give the same answers as the plain implementations they replace (issue 3):
pose checks (batched) word each problem as before, shard sha256 as a re-read of the file computes it."""

import json

import numpy as np
import pytest

from tests.data.fixtures import FakeSource
from tests.data.io_frames import make_frames
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.validate import frame_problems, pose_problems
from tritool.data.schema import FrameShardWriter
from tritool.store.writer import sha256_file


def test_part_records_and_manifest_are_plain_json(tmp_path):
    m = ingest(FakeSource(n=2), tmp_path, IngestOptions(command="t"))
    assert (tmp_path / "manifest.json").read_text() == json.dumps(m) + "\n"
    parts = sorted((tmp_path / "parts").iterdir())
    assert parts
    for p in parts:
        rec = json.loads(p.read_text())
        assert p.read_text() == json.dumps(rec) + "\n" and rec["shards"]


@pytest.mark.parametrize("image_bytes, max_bytes", [(None, 3000), (300_001, 700_000), (1_500_001, 5_000_000)],
                         ids=["small-batches", "mapped-windows", "hash-stride"])
def test_shard_sha256_matches_the_file(tmp_path, image_bytes, max_bytes):
    """The writer hashes what it wrote every HASH_STRIDE (4 MB) and at the end of each shard: stretches
    under 256 kB read back, longer ones through a window mapped from an unaligned offset. The digest must
    be the whole file's."""
    frames = make_frames(6)
    if image_bytes:
        rng = np.random.default_rng(0)
        for f in frames:
            f.cameras[0].image_bytes = rng.integers(0, 256, image_bytes, dtype=np.uint8).tobytes()
    w = FrameShardWriter(tmp_path, "u", max_bytes=max_bytes)
    for f in frames:
        w.write(f)
    shards = w.close()
    assert len(shards) > 1
    for s in shards:
        p = tmp_path / s["file"]
        assert s["sha256"] == sha256_file(p) and s["bytes"] == p.stat().st_size
    assert not list(tmp_path.glob(".*.tmp"))


def test_pose_checks_word_each_problem_in_frame_order():
    f = make_frames(1)[0]
    a, b = f.cameras[0], f.cameras[1]
    f.T_world_ego = np.full((4, 4), np.nan)
    a.T_ego_cam = np.diag([1.0, 1.0, -1.0, 1.0])  # a reflection: det -1, so |det - 1| = 2
    a.T_world_ego = np.eye(4) * np.array([1, 1, 1 + 9e-5, 1])  # rotation error 1.8e-4 > 1e-4
    b.T_ego_cam = np.eye(4) * np.array([1, 1, 1 + 4e-5, 1])  # 8e-5: below the limit, fine
    b.T_world_ego = np.eye(3)
    last = np.eye(4)
    last[3, 0] = 1e-6
    f.cameras[2].T_ego_cam = last
    wa, wb, wc = (f"camera {c.name}" + (f" ({c.source_ref})" if c.source_ref else "") for c in f.cameras[:3])
    got = [p for p in frame_problems(f) if "T_" in p]
    assert got == [
        "T_world_ego has NaN/inf values",
        f"{wa} T_ego_cam rotation is not orthonormal (error 2)",
        f"{wa} T_world_ego rotation is not orthonormal (error 0.00018)",
        f"{wb} T_world_ego has shape (3, 3), expected (4, 4)",
        f"{wc} T_ego_cam last row is [1e-06, 0.0, 0.0, 1.0], expected [0, 0, 0, 1]",
    ]
    assert pose_problems([], []) == [] and pose_problems([np.eye(4)], ["x"]) == [None]


def test_intrinsics_checks_word_each_problem():
    f = make_frames(1)[0]
    a, b, c = f.cameras[:3]
    a.K = np.array([[-5.0, 0, 8], [0, 10, 6], [0, 0, 1]])
    a.distortion = np.array([0.1, np.inf, 0, 0, 0])
    b.K = np.eye(3)
    b.K[1, 2] = np.nan
    b.distortion_model = "fisheye42"
    c.K = np.eye(4)
    wa, wb, wc = (f"camera {x.name}" + (f" ({x.source_ref})" if x.source_ref else "") for x in (a, b, c))
    assert frame_problems(f) == [
        f"{wa} focal lengths must be positive (fx=-5.0, fy=10.0)",
        f"{wa} distortion has NaN/inf",
        f"{wb} K is not a finite 3x3 matrix",
        f"{wb} unknown distortion model 'fisheye42'",
        f"{wc} K is not a finite 3x3 matrix",
    ]


def test_ftheta_distortion_checks():
    f = make_frames(1)[0]
    a, b, c = f.cameras[:3]
    for cam in (a, b, c):
        cam.distortion_model = "ftheta"
    a.distortion = np.array([0.0, 500.0, 0, 0, 0, 0.0, 0.002, 0, 0, 0])  # fine
    b.distortion = np.array([0.0, 500.0, 0, 0, 0])  # the backward polynomial missing
    c.distortion = np.array([0.0, -500.0, 0, 0, 0, 0.0, 0.002, 0, 0, 0])  # falls from the axis
    wb, wc = (f"camera {x.name}" + (f" ({x.source_ref})" if x.source_ref else "") for x in (b, c))
    assert frame_problems(f) == [
        f"{wb} ftheta distortion has 5 coefficients, expected 10 (fw_poly_0..4, bw_poly_0..4)",
        f"{wc} ftheta fw_poly [0.0, -500.0, 0.0, 0.0, 0.0] does not rise at theta = 0 (need fw_poly_1 > 0)",
    ]


def test_nuscenes_frames_do_not_share_calibration_arrays(repo_root):
    from tritool.data.sources import open_source

    src = open_source(repo_root / "sample_data" / "nuscenes", "nuscenes")
    f0, f1 = list(src.frames(src.units()[0]))[:2]
    f0.cameras[0].K[0, 0] = -1.0
    f0.cameras[0].T_ego_cam[0, 3] = 1e9
    assert f1.cameras[0].K[0, 0] > 0 and f1.cameras[0].T_ego_cam[0, 3] != 1e9


def test_everything_fsynced_before_the_manifest(tmp_path, monkeypatch):
    import tritool.data.frame_shards as shards
    import tritool.store.writer as writer

    events = []
    real_fsync, real_write = writer._fsync_path, shards.write_json_atomic
    monkeypatch.setattr(writer, "_fsync_path", lambda p: (events.append(("fsync", p.name)), real_fsync(p)))
    monkeypatch.setattr(shards, "write_json_atomic",
                        lambda p, data, **kw: (events.append(("write", p.name)), real_write(p, data, **kw)))
    m = ingest(FakeSource(n=2), tmp_path, IngestOptions(command="t"))
    synced = {name for kind, name in events if kind == "fsync"}
    assert {s["file"] for s in m["shards"]} | {f"{u}.json" for u in m["units"]} <= synced
    assert events[-1] == ("write", "manifest.json")


def test_background_write_error_surfaces_and_abort_leaves_nothing(tmp_path, monkeypatch):
    """A failure in the shard writer's thread (disk full, say) is raised in the caller, by the next
    write() or by close(), as one line naming the shard; abort() then removes every shard of the unit,
    renamed or not."""
    import tritool.store.writer as shards
    from tritool.errors import TritoolError

    real = shards._write_batch
    calls = []

    def failing(writer, sink, hash, batch):
        calls.append(1)
        if len(calls) == 4:
            raise OSError(28, "No space left on device")
        real(writer, sink, hash, batch)

    monkeypatch.setattr(shards, "_write_batch", failing)
    w = FrameShardWriter(tmp_path, "u", max_bytes=3000, max_pending_bytes=0)
    with pytest.raises(TritoolError, match=r"u-0000\d\.arrow: cannot write \(No space left on device\)$"):
        for f in make_frames(8):
            w.write(f)
        w.close()
    assert w.shards, "the first shards were finished (renamed) before the failure"
    w.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_frame_with_another_camera_set_is_refused_or_skipped(tmp_path):
    """The unit's rig comes from its first frame; a later frame with other cameras is an error naming both
    sets (or, with skip_bad, a counted skip). The same cameras in another order are fine: they are put in
    the rig's order (front first)."""
    import pytest

    from tritool.data.frame_shards import ShardSet
    from tritool.errors import TritoolError

    class OddFrames(FakeSource):
        def frames(self, unit):
            for f in super().frames(unit):
                if f.frame_index == 1:
                    f.cameras.reverse()
                if f.frame_index == 2:
                    f.cameras[0].name = "CAM_LEFT"
                yield f

    with pytest.raises(TritoolError, match=r"cameras \['CAM_LEFT', 'CAM_FRONT'\] differ from the unit's "
                                           r"\['CAM_FRONT', 'CAM_BACK'\]"):
        ingest(OddFrames(scenes=["a"]), tmp_path / "strict", IngestOptions(command="t"))
    m = ingest(OddFrames(scenes=["a"]), tmp_path / "skip", IngestOptions(command="t", skip_bad=True))
    assert m["totals"]["frames"] == 2 and len(m["skipped"]) == 1 and "CAM_LEFT" in m["skipped"][0]["reason"]
    ds = ShardSet(tmp_path / "skip")
    assert [[c.name for c in f.cameras] for f in ds.iter_frames()] == [["CAM_FRONT", "CAM_BACK"]] * 2


def test_shard_sha256_without_mmap(tmp_path, monkeypatch):
    """On a file system that cannot map files the writer reads each batch back instead: same digest."""
    import mmap

    import tritool.store.writer as shards

    def no_mmap(*args, **kwargs):
        raise OSError(19, "No such device")

    monkeypatch.setattr(shards.mmap, "mmap", no_mmap)
    frames = make_frames(3)
    for f in frames:
        f.cameras[0].image_bytes = bytes(range(256)) * 1200  # 307 kB: would be a mapped window
    w = FrameShardWriter(tmp_path, "u")
    for f in frames:
        w.write(f)
    (s,) = w.close()
    monkeypatch.setattr(shards.mmap, "mmap", mmap.mmap)
    assert s["sha256"] == sha256_file(tmp_path / s["file"])


def test_failing_fsync_before_the_manifest_is_one_line_and_no_manifest(tmp_path, monkeypatch):
    import tritool.store.writer as shards
    from tritool.errors import TritoolError

    real = shards._fsync_path

    def failing(path):
        if path.suffix == ".arrow":
            raise OSError(5, "Input/output error")
        real(path)

    monkeypatch.setattr(shards, "_fsync_path", failing)
    with pytest.raises(TritoolError, match=r"\.arrow: cannot write \(Input/output error\)$"):
        ingest(FakeSource(n=2), tmp_path, IngestOptions(command="t"))
    assert not (tmp_path / "manifest.json").exists()


def test_unit_finishing_behind_the_next_ones_fails_cleanly(tmp_path, monkeypatch):
    """Units finish (last batches, footer, fsync, part record) in their writer's thread while the next
    units are read, at most UNITS_BEHIND (2) behind. A disk failure in that finish is one line naming the
    shard; the failing unit leaves no shard and no part record, the units read meanwhile are finished
    properly, and a rerun redoes only the failed unit and those never started."""
    import tritool.store.writer as shards
    from tritool.errors import TritoolError
    from tritool.store.parts import read_part
    from tritool.jobs.units import UNITS_BEHIND

    assert UNITS_BEHIND == 2
    real = shards._finish_shard

    def failing(writer, sink, digest):
        if "b-00000" in str(digest.file.name):
            raise OSError(5, "Input/output error")
        real(writer, sink, digest)

    monkeypatch.setattr(shards, "_finish_shard", failing)
    scenes = ("a", "b", "c", "d", "e", "f")
    src = FakeSource(scenes=scenes, n=2)
    with pytest.raises(TritoolError, match=r"b-00000\.arrow: cannot write \(Input/output error\)$"):
        ingest(src, tmp_path, IngestOptions(command="t"))
    assert src.visited == ["a", "b", "c", "d", "e"]  # b's failure is collected once e has been read
    assert [u for u in "abcde" if read_part(tmp_path, u) is not None] == ["a", "c", "d", "e"]
    assert sorted(p.name for p in tmp_path.glob("*.arrow")) == [f"{u}-00000.arrow" for u in "acde"]
    assert not list(tmp_path.rglob("*.tmp")) and not (tmp_path / "manifest.json").exists()

    monkeypatch.setattr(shards, "_finish_shard", real)
    rerun = FakeSource(scenes=scenes, n=2)
    m = ingest(rerun, tmp_path, IngestOptions(command="t"))
    assert rerun.visited == ["b", "f"]
    assert [s["file"] for s in m["shards"]] == [f"{u}-00000.arrow" for u in scenes]


def test_reading_error_waits_for_the_unit_behind(tmp_path):
    """A unit that fails while reading raises at once, and the unit finishing behind it still ends with
    its part record (a rerun skips it)."""
    from tritool.store.parts import read_part
    from tritool.errors import TritoolError

    src = FakeSource(scenes=("a", "b"), n=2, fail_scene="b", fail_after=1, fail_with=lambda: TritoolError("bad frame"))
    with pytest.raises(TritoolError, match="bad frame"):
        ingest(src, tmp_path, IngestOptions(command="t"))
    assert read_part(tmp_path, "a") is not None and read_part(tmp_path, "b") is None
    assert sorted(p.name for p in tmp_path.glob("*.arrow")) == ["a-00000.arrow"]


def test_close_then_runs_in_the_writer_thread_after_the_last_shard(tmp_path):
    import threading

    seen = {}

    def then(shards):
        seen["thread"] = threading.current_thread().name
        seen["on_disk"] = [(tmp_path / s["file"]).stat().st_size == s["bytes"] for s in shards]
        return len(shards)

    w = FrameShardWriter(tmp_path, "u", max_bytes=3000)
    for f in make_frames(5):
        w.write(f)
    assert w.rows == 5
    assert w.close_then(then).result() > 1
    assert seen["thread"].startswith("shard-writer") and all(seen["on_disk"])
    # nothing written: then() runs at once, with no shards
    assert FrameShardWriter(tmp_path, "empty").close_then(lambda shards: shards).result() == []


def test_nuscenes_pose_rows_hand_cases():
    """calibrated_sensor / ego_pose rows -> T (rotation w, x, y, z), and each bad row's message."""
    from tritool.data.sources.base import BadRecord
    from tritool.data.sources.nuscenes.source import _pose

    s = 0.5 ** 0.5
    T = _pose({"translation": [1, 2, 3], "rotation": [s, 0, 0, s]}, "ego_pose.json")  # 90 deg yaw
    assert np.allclose(T, [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], atol=1e-12)
    bad = {
        "missing": ({"translation": [1, 2, 3]}, "translation/rotation missing or not numeric ('rotation')"),
        "text": ({"translation": ["x", 0, 0], "rotation": [1, 0, 0, 0]}, "missing or not numeric"),
        "not arrays": ({"translation": "1,2,3", "rotation": [1, 0, 0, 0]}, "missing or not numeric"),
        "short": ({"translation": [1, 2], "rotation": [1, 0, 0, 0]},
                  "translation must have 3 values and rotation 4 (w,x,y,z), got (2,), (4,)"),
        "nan": ({"translation": [1, float("nan"), 3], "rotation": [1, 0, 0, 0]}, "NaN/inf in translation [1.0, nan, 3.0]"),
    }
    for name, (row, msg) in bad.items():
        r = _pose(row, "cs.json")
        assert isinstance(r, BadRecord) and r.where == "cs.json" and msg in r.reason, (name, r)


def test_part_record_follows_its_shards_fsync_and_resume_trusts_it(tmp_path, monkeypatch):
    """A unit's part record is written only after every one of its shards was fsynced, and says so
    (`shards_fsynced`); a resume then checks those shards' sizes, not their hashes. Records without the
    mark (older runs) are still re-hashed, and a shard of another size is redone either way."""
    import json as _json

    import tritool.store.parts as parts
    import tritool.store.writer as writer
    from tritool.store.parts import part_path, read_part

    events = []
    real_fsync, real_write = writer._fsync_path, parts.write_json_atomic
    monkeypatch.setattr(writer, "_fsync_path", lambda p: (events.append(("fsync", p.name)), real_fsync(p)))
    monkeypatch.setattr(parts, "write_json_atomic",
                        lambda p, data, **kw: (events.append(("write", p.name)), real_write(p, data, **kw)))
    ingest(FakeSource(scenes=("a", "b"), n=3), tmp_path, IngestOptions(command="t", max_shard_bytes=2500))
    for unit in "ab":
        rec = _json.loads(part_path(tmp_path, unit).read_text())
        assert rec["shards_fsynced"] is True and len(rec["shards"]) > 1
        written = events.index(("write", f"{unit}.json"))
        assert all(events.index(("fsync", s["file"])) < written for s in rec["shards"])

    monkeypatch.setattr(parts, "sha256_file", lambda p: pytest.fail(f"re-hashed {p}"))
    assert read_part(tmp_path, "a") is not None
    shard = tmp_path / _json.loads(part_path(tmp_path, "a").read_text())["shards"][0]["file"]
    shard.write_bytes(shard.read_bytes() + b"x")
    assert read_part(tmp_path, "a") is None  # size changed

    monkeypatch.setattr(parts, "sha256_file", sha256_file)
    rec = _json.loads(part_path(tmp_path, "b").read_text())
    del rec["shards_fsynced"]
    part_path(tmp_path, "b").write_text(_json.dumps(rec))
    first = tmp_path / rec["shards"][0]["file"]
    data = bytearray(first.read_bytes())
    data[100] ^= 0xFF
    first.write_bytes(bytes(data))
    assert sha256_file(first) != rec["shards"][0]["sha256"]
    assert read_part(tmp_path, "b") is None  # no mark: hashed, and the flipped byte found


def test_part_record_write_failure_is_one_line_and_leaves_nothing_of_the_unit(tmp_path, monkeypatch):
    import tritool.jobs.ingest as ingest_mod
    from tritool.store.parts import read_part
    from tritool.errors import TritoolError

    real = ingest_mod.write_part

    def failing(out_dir, record, durable=True):
        if record["unit"] == "b":
            raise OSError(28, "No space left on device")
        real(out_dir, record, durable)

    monkeypatch.setattr(ingest_mod, "write_part", failing)
    with pytest.raises(TritoolError, match=r"parts/b\.json: cannot write \(No space left on device\)$"):
        ingest(FakeSource(scenes=("a", "b"), n=2), tmp_path, IngestOptions(command="t"))
    assert read_part(tmp_path, "a") is not None and read_part(tmp_path, "b") is None
    assert sorted(p.name for p in tmp_path.glob("*.arrow")) == ["a-00000.arrow"]
    assert not list(tmp_path.rglob("*.tmp")) and not (tmp_path / "manifest.json").exists()
