"""The ingest hot paths give the same answers as the plain implementations they replace (issue 3):
pose checks as `_pose_problem` words them, shard sha256 as a re-read of the file computes it."""

import json

import numpy as np
import pytest

from tests.data.fixtures import FakeSource
from tests.data.io_frames import make_frames
from tritool.data.ingest import IngestOptions, ingest
from tritool.data.shards import ShardWriter, sha256_file
from tritool.data.validate import _pose_problem, frame_problems


def test_part_records_and_manifest_are_plain_json(tmp_path):
    m = ingest(FakeSource(n=2), tmp_path, IngestOptions(command="t"))
    assert (tmp_path / "manifest.json").read_text() == json.dumps(m) + "\n"
    parts = sorted((tmp_path / "parts").iterdir())
    assert parts
    for p in parts:
        rec = json.loads(p.read_text())
        assert p.read_text() == json.dumps(rec) + "\n" and rec["shards"]


def test_shard_sha256_matches_the_file(tmp_path):
    w = ShardWriter(tmp_path, "u", max_bytes=3000)
    for f in make_frames(6):
        w.write(f)
    shards = w.close()
    assert len(shards) > 1
    for s in shards:
        p = tmp_path / s["file"]
        assert s["sha256"] == sha256_file(p) and s["bytes"] == p.stat().st_size
    assert not list(tmp_path.glob(".*.tmp"))


def _plain_pose_problems(frame) -> list[str]:
    out = []
    if p := _pose_problem(frame.T_world_ego, "T_world_ego"):
        out.append(p)
    for c in frame.cameras:
        where = f"camera {c.name}" + (f" ({c.source_ref})" if c.source_ref else "")
        if p := _pose_problem(c.T_ego_cam, f"{where} T_ego_cam"):
            out.append(p)
        if c.T_world_ego is not None and (p := _pose_problem(c.T_world_ego, f"{where} T_world_ego")):
            out.append(p)
    return out


@pytest.mark.parametrize("case", range(12))
def test_pose_checks_same_as_one_at_a_time(case):
    f = make_frames(1)[0]
    rng = np.random.default_rng(case)
    bad = [np.eye(4) * np.array([1, 1, 1 + 9e-5, 1]),  # rotation error just below the 1e-4 limit
           np.eye(4) * np.array([1, 1, 1 + 2e-4, 1]),  # just above
           np.diag([1.0, 1.0, -1.0, 1.0]),  # reflection
           np.full((4, 4), np.nan), np.eye(3), np.eye(4) + np.eye(4, k=-3) * 1e-6]
    targets = [(f, "T_world_ego")] + [(c, a) for c in f.cameras for a in ("T_ego_cam", "T_world_ego")]
    for obj, attr in [targets[i] for i in rng.choice(len(targets), size=rng.integers(1, 4), replace=False)]:
        setattr(obj, attr, bad[rng.integers(len(bad))])
    if case % 3 == 0:
        f.cameras[1].T_world_ego = None
    got = [p for p in frame_problems(f) if "T_" in p]
    assert got == _plain_pose_problems(f)


def test_nuscenes_frames_do_not_share_calibration_arrays(repo_root):
    from tritool.data.sources import open_source

    src = open_source(repo_root / "sample_data" / "nuscenes", "nuscenes")
    f0, f1 = list(src.frames(src.units()[0]))[:2]
    f0.cameras[0].K[0, 0] = -1.0
    f0.cameras[0].T_ego_cam[0, 3] = 1e9
    assert f1.cameras[0].K[0, 0] > 0 and f1.cameras[0].T_ego_cam[0, 3] != 1e9


def test_everything_fsynced_before_the_manifest(tmp_path, monkeypatch):
    import tritool.data.shards as shards

    events = []
    real_fsync, real_write = shards._fsync_path, shards.write_json_atomic
    monkeypatch.setattr(shards, "_fsync_path", lambda p: (events.append(("fsync", p.name)), real_fsync(p)))
    monkeypatch.setattr(shards, "write_json_atomic",
                        lambda p, data, **kw: (events.append(("write", p.name)), real_write(p, data, **kw)))
    m = ingest(FakeSource(n=2), tmp_path, IngestOptions(command="t"))
    synced = {name for kind, name in events if kind == "fsync"}
    assert {s["file"] for s in m["shards"]} | {f"{u}.json" for u in m["units"]} <= synced
    assert events[-1] == ("write", "manifest.json")
