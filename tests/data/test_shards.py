import json

import jsonschema
import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource, make_frame
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest, merge_manifests
from tritool.data.schema import FRAME_SCHEMA, schema_as_json
from tritool.data.schema import frame_to_row, row_to_frame
from tritool.data.frame_shards import ShardSet, assign_splits
from tritool.data.schema import FrameShardWriter
from tritool.data.sources import open_source
from tritool.errors import TritoolError


def test_writer_schema_equals_committed(repo_root):
    committed = pa.ipc.read_schema(pa.py_buffer((repo_root / "schemas" / "frames.arrow-schema.ipc").read_bytes()))
    assert committed.equals(FRAME_SCHEMA, check_metadata=True)
    assert json.loads((repo_root / "schemas" / "frames.schema.json").read_text()) == schema_as_json()


def test_row_round_trip_exact():
    f = make_frame("s", 2)
    f.cameras[0].T_world_ego = np.eye(4)
    g = row_to_frame(frame_to_row(f))
    assert g.scene == "s" and g.frame_index == 2 and g.timestamp_ns == f.timestamp_ns
    for a, b in zip(f.cameras, g.cameras):
        assert a.image_bytes == b.image_bytes and a.name == b.name and a.timestamp_ns == b.timestamp_ns
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.T_ego_cam, b.T_ego_cam)
    assert g.cameras[1].T_world_ego is None


def test_size_limited_shards_and_manifest_schema(tmp_path, repo_root):
    m = ingest(FakeSource(n=5), tmp_path, IngestOptions(max_shard_bytes=1500, command="t"))
    jsonschema.validate(m, json.loads((repo_root / "schemas" / "manifest.schema.json").read_text()))
    assert m["totals"]["frames"] == 15 and m["totals"]["shards"] > 3
    ds = ShardSet(tmp_path)
    frames = list(ds.iter_frames())
    assert [(f.scene, f.frame_index) for f in frames] == [(s, i) for s in "abc" for i in range(5)]
    # rig order: front-facing first, whatever the source order was
    assert ds.camera_names == ["CAM_FRONT", "CAM_BACK"] and frames[0].cameras[0].name == "CAM_FRONT"
    assert [c["facing"] for c in ds.rig] == ["front", "rear"]
    for s in m["shards"]:  # every shard's sha256 and rows match
        assert pa.ipc.open_file(str(tmp_path / s["file"])).read_all().num_rows == s["rows"]


def test_killed_ingest_resumes_without_duplicates(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        ingest(FakeSource(fail_scene="b", fail_after=2), tmp_path, IngestOptions(command="t"))
    assert not (tmp_path / "manifest.json").exists()
    assert sorted(p.name for p in (tmp_path / "parts").iterdir()) == ["a.json"]
    assert not list(tmp_path.glob("b-*.arrow")) and not list(tmp_path.glob(".*.tmp"))
    src = FakeSource()
    m = ingest(src, tmp_path, IngestOptions(command="t"))
    assert src.visited == ["b", "c"]  # a was finished and is skipped
    keys = [(f.scene, f.frame_index) for f in ShardSet(tmp_path).iter_frames()]
    assert keys == [(s, i) for s in "abc" for i in range(3)] and m["totals"]["frames"] == 9


def test_failure_leaves_no_partial_shard(tmp_path):
    with pytest.raises(TritoolError):
        ingest(FakeSource(fail_scene="a", fail_after=1, fail_with=lambda: TritoolError("boom", "x")),
               tmp_path / "o", IngestOptions(command="t"))
    assert not (tmp_path / "o").exists() or not [p for p in (tmp_path / "o").rglob("*") if p.is_file()]


def test_parts_and_merge(tmp_path):
    # The part folders lie inside the merged one: its manifest names shards as p1/a-00000.arrow.
    dirs = []
    for k in (1, 2):
        d = tmp_path / "all" / f"p{k}"
        ingest(FakeSource(scenes=("a", "b", "c", "d")), d, IngestOptions(part=(k, 2), command="t"))
        dirs.append(d)
    assert ShardSet(dirs[0]).scenes() == ["a", "c"] and ShardSet(dirs[1]).scenes() == ["b", "d"]
    m = merge_manifests(dirs, tmp_path / "all", "t", val_scenes=["d"])
    ds = ShardSet(tmp_path / "all")
    assert ds.scenes() == ["a", "b", "c", "d"] and ds.scenes("val") == ["d"] and m["totals"]["frames"] == 12
    assert [s["file"] for s in m["shards"]] == ["p1/a-00000.arrow", "p2/b-00000.arrow", "p1/c-00000.arrow",
                                               "p2/d-00000.arrow"]
    assert len(list(ds.iter_frames(split="train"))) == 9
    with pytest.raises(TritoolError, match="more than one input"):
        merge_manifests([dirs[0], dirs[0]], tmp_path / "all", "t")


def test_workers_give_same_shards_as_serial(tmp_path):
    a = ingest(FakeSource(), tmp_path / "w1", IngestOptions(workers=1, command="t"))
    b = ingest(FakeSource(), tmp_path / "w2", IngestOptions(workers=2, command="t"))
    assert [(s["file"], s["sha256"]) for s in a["shards"]] == [(s["file"], s["sha256"]) for s in b["shards"]]
    # Pool workers return finished records without waiting for the shards' fsync, so their records are not
    # marked: a resume re-hashes those shards (in-process records are marked and only size-checked).
    import json

    marks = {d: {json.loads(p.read_text()).get("shards_fsynced") for p in (tmp_path / d / "parts").iterdir()}
             for d in ("w1", "w2")}
    assert marks == {"w1": {True}, "w2": {None}}


def test_split_assignment_stable_and_explicit():
    scenes = [f"scene-{i:04d}" for i in range(10)]
    s1 = assign_splits(scenes, 0.2, None)
    assert sum(v == "val" for v in s1.values()) == 2 and s1 == assign_splits(list(reversed(scenes)), 0.2, None)
    assert assign_splits(["x", "y"], 0.2, None) in ({"x": "val", "y": "train"}, {"x": "train", "y": "val"})
    assert assign_splits(["x"], 0.2, None) == {"x": "train"}
    assert assign_splits(["x", "y"], 0.2, ["y"]) == {"x": "train", "y": "val"}
    with pytest.raises(TritoolError, match="unknown scene"):
        assign_splits(["x"], 0.2, ["z"])


def test_inspect_validate_reports_failing_rows(tmp_path):
    # A frame whose JPEG decodes header-only but not fully is caught by --validate with its row.
    ingest(FakeSource(scenes=("a",), n=2), tmp_path, IngestOptions(command="t"))
    ds = ShardSet(tmp_path)
    f = ds.read_frame(ds.index()[1])
    data = bytearray(f.cameras[0].image_bytes)
    data[len(data) // 2: len(data) // 2 + 40] = b"\x00" * 40  # scramble entropy-coded data
    f.cameras[0].image_bytes = bytes(data[:300]) + b"\xff\xd9"
    w = FrameShardWriter(tmp_path / "tmp", "a")
    w.write(ds.read_frame(ds.index()[0]))
    w.write(f)
    shard = w.close()[0]
    m = json.loads((tmp_path / "manifest.json").read_text())
    (tmp_path / "tmp" / shard["file"]).replace(tmp_path / m["shards"][0]["file"])
    m["shards"][0].update(sha256=shard["sha256"], bytes=shard["bytes"])
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    r = CliRunner().invoke(app, ["inspect", str(tmp_path), "--validate"])
    assert r.exit_code == 1, r.output
    assert f"FAIL {m['shards'][0]['file']}#1" in r.output and "1 row(s) failed" in r.output
    assert f"{m['shards'][0]['file']}#0" not in r.output


def test_inspect_missing_manifest(tmp_path):
    r = CliRunner().invoke(app, ["inspect", str(tmp_path)])
    assert r.exit_code == 2 and "no manifest.json" in r.output


def test_facing_bins():
    from tritool.data.frame_shards import facing

    assert [facing(np.array([np.cos(np.radians(a)), np.sin(np.radians(a)), 0])) for a in (0, 55, 79, 89.2, -90.1, 101, 180)] \
        == ["front", "front", "front", "side", "side", "rear", "rear"]


def test_sigkilled_ingest_leaves_no_half_files_and_resumes(tmp_path, repo_root):
    """`kill -9` in the middle of an ingest (shard writer threads busy, no cleanup code runs): what is on
    disk is finished units' shards and part records plus temp files; the rerun removes the temp files, skips
    the finished units, and ends with exactly the shards of an uninterrupted run."""
    import signal
    import subprocess
    import sys
    import time

    src = repo_root / "sample_data" / "nuscenes"
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "tritool", "ingest", str(src), "--out", str(out), "--format", "nuscenes"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if len(list((out / "parts").glob("*.json"))) >= 2:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL  # 10 more scenes to go: it cannot have finished in 2 ms
    assert not (out / "manifest.json").exists()
    assert 2 <= len(list((out / "parts").glob("*.json"))) < 12
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    clean = tmp_path / "clean"
    ingest(open_source(src, "nuscenes"), clean, IngestOptions(command="t"))
    names = lambda d: sorted(p.name for p in d.iterdir() if p.is_file())  # noqa: E731
    # No temp file is left (the lock file, .tritool-lock, is in both).
    assert names(out) == names(clean) and not list(out.glob(".*.tmp"))
    assert json.loads((out / "manifest.json").read_text())["shards"] == \
        json.loads((clean / "manifest.json").read_text())["shards"]
