"""ingest --engine ray on a real local Ray cluster: the same shards and part records as --workers 1, a worker
killed mid-unit retried with nothing lost or duplicated, an interrupted driver resumed, a unit's error as one line."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tests.ray.sources import KillOnceSource
from tritool.atomic import is_tmp_name
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.errors import TritoolError


def folder(d: Path) -> dict[str, bytes]:
    """Every file of a shards folder (shards, part records, manifest) but the lock, by relative path."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()
            and p.name != ".tritool-lock"}


def test_ray_ingest_matches_one_worker_byte_for_byte(ray_cluster, repo_root, tmp_path):
    """The CLI on the bundled nuScenes sample: shards, part records and manifest byte-equal to --workers 1's,
    but for the manifest's command line."""
    src = str(repo_root / "sample_data" / "nuscenes")
    import sys

    argv = sys.argv
    sys.argv = ["tritool", "ingest", "(w1)"]  # what the manifest's command line records (CliRunner keeps argv)
    r1 = CliRunner().invoke(app, ["ingest", src, "--out", str(tmp_path / "w1"), "--format", "nuscenes",
                                  "--scenes", "synth-0000,synth-0001,synth-0002"])
    sys.argv = ["tritool", "ingest", "(ray)", "--engine", "ray"]
    r2 = CliRunner().invoke(app, ["ingest", src, "--out", str(tmp_path / "ray"), "--format", "nuscenes",
                                  "--scenes", "synth-0000,synth-0001,synth-0002", "--engine", "ray"])
    sys.argv = argv
    assert r1.exit_code == 0 and r2.exit_code == 0, r1.output + r2.output
    a, b = folder(tmp_path / "w1"), folder(tmp_path / "ray")
    assert sorted(a) == sorted(b) and len([n for n in a if n.endswith(".arrow")]) == 3
    assert {n: v for n, v in a.items() if n != "manifest.json"} == {n: v for n, v in b.items() if n != "manifest.json"}
    ma, mb = json.loads(a["manifest.json"]), json.loads(b["manifest.json"])
    assert "--engine ray" in mb.pop("command") and "--engine" not in ma.pop("command") and ma == mb


def test_worker_killed_mid_unit_is_retried_without_duplicates(ray_cluster, tmp_path):
    """Unit b's worker is SIGKILLed after two frames (one shard already renamed into place: 1-frame shards):
    Ray reruns the task in a new process; the folder ends as a run without the kill (no temp file, no extra
    shard)."""
    marker = tmp_path / "tries"
    src = KillOnceSource(marker=str(marker))
    ingest(src, tmp_path / "ray", IngestOptions(engine="ray", max_shard_bytes=1, command="t"))
    tries = marker.read_text().split()
    assert len(tries) == 2 and tries[0] != tries[1]  # two tries, in two processes: the first was killed
    ingest(FakeSource(), tmp_path / "w1", IngestOptions(max_shard_bytes=1, command="t"))
    a, b = folder(tmp_path / "w1"), folder(tmp_path / "ray")
    assert a == b and len([n for n in a if n.startswith("b-")]) == 3
    assert not [p for p in (tmp_path / "ray").rglob("*") if is_tmp_name(p.name)]


def test_interrupted_driver_resumes(ray_cluster, tmp_path):
    """Ctrl-C in the driver after the first finished unit: the running tasks are cancelled, no manifest; the
    rerun skips the finished unit(s) and ends with the shards of an uninterrupted run."""
    out = tmp_path / "ray"
    opts = IngestOptions(engine="ray", command="t")

    def interrupt(unit, done, total):
        if unit != "skip":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ingest(FakeSource(scenes=("a", "b", "c", "d")), out, opts, interrupt)
    assert not (out / "manifest.json").exists() and len(list((out / "parts").glob("*.json"))) >= 1
    seen = []
    ingest(FakeSource(scenes=("a", "b", "c", "d")), out, opts, lambda u, d, t: seen.append((u, d)))
    assert seen[0][0] == "skip" and 1 <= seen[0][1] < 4
    ingest(FakeSource(scenes=("a", "b", "c", "d")), tmp_path / "w1", IngestOptions(command="t"))
    assert folder(out) == folder(tmp_path / "w1")


def test_unit_error_is_one_line_naming_the_unit(ray_cluster, tmp_path):
    bad = functools.partial(TritoolError, "calibration has a NaN", "scene-b/calib.json")
    with pytest.raises(TritoolError) as e:
        ingest(FakeSource(fail_scene="b", fail_after=1, fail_with=bad), tmp_path / "o",
               IngestOptions(engine="ray", command="t"))
    line = e.value.one_line()
    assert line == "scene-b/calib.json: unit 'b' (Ray): calibration has a NaN"
    assert not list((tmp_path / "o").glob("b-*")) and not (tmp_path / "o" / "parts" / "b.json").exists()


def test_killed_actor_is_restarted_and_its_unit_redone(ray_cluster, tmp_path):
    """The actor pool export-tokens runs on: an actor SIGKILLed mid-unit is restarted (its load runs again) and
    the unit retried; every unit ends with one record."""
    from tests.ray.sources import load_counting, unit_killing_once
    from tritool.data.sources.base import Unit
    from tritool.jobs.ray_units import run_units_on_actors

    log, marker = tmp_path / "loads", tmp_path / "killed"
    units = [Unit(id=u) for u in ("a", "b", "c")]
    records = run_units_on_actors(units, lambda u: None, unit_killing_once, lambda u: (u.id, "b", str(marker)), 1,
                                  load=load_counting, load_args=(str(log),))
    assert sorted(records) == ["a", "b", "c"] and marker.exists()
    starts = log.read_text().split()
    assert len(starts) == 2 and records["a"]["pid"] == int(starts[0]) and records["b"]["pid"] == int(starts[1])
