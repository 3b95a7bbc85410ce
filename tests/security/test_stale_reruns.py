"""A rerun never reuses output made from other inputs or options (issue 15 item 2).

Before: `ingest nuscenes --out X` then `ingest waymo_v2 --out X` said "resuming: 1 of 1 units already done"
and left nuScenes shards under a Waymo manifest; `--cameras` on a rerun was ignored; export-tokens reused
token shards of another patch size."""

import json
import os
import shutil

import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.store.parts import read_part
from tritool.errors import TritoolError

runner = CliRunner()


def _one_line(output: str) -> str:
    lines = [l for l in output.splitlines() if l.startswith("error:")]
    assert len(lines) == 1, output
    return lines[0]


def test_ingest_of_another_source_into_the_same_out_is_refused_then_overwritten(repo_root, tmp_path):
    out = tmp_path / "X"
    nus = ["ingest", str(repo_root / "sample_data" / "nuscenes"), "--out", str(out), "--scenes", "synth-0000"]
    way = ["ingest", str(repo_root / "sample_data" / "waymo_v2"), "--out", str(out)]
    assert runner.invoke(app, nus).exit_code == 0
    before = json.loads((out / "manifest.json").read_text())
    res = runner.invoke(app, way)
    assert res.exit_code == 2, res.output
    line = _one_line(res.output)
    assert "parts/synth-0000.json" in line and "--format" in line and '"nuscenes"' in line and '"waymo-v2"' in line
    assert "resuming" not in res.output and "--overwrite" in line
    assert json.loads((out / "manifest.json").read_text()) == before  # nothing changed

    res = runner.invoke(app, [*way, "--overwrite"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "manifest.json").read_text())
    assert m["source"]["format"] == "waymo-v2" and [s["name"] for s in m["scenes"]] == ["synth-0000"]
    fp = json.loads((out / "parts" / "synth-0000.json").read_text())["fingerprint"]
    assert fp["source_format"] == "waymo-v2" and fp["source"] == os.path.realpath(repo_root / "sample_data" / "waymo_v2")
    # exactly the shards of a Waymo ingest into a new folder (the nuScenes ones differ)
    clean = tmp_path / "clean"
    assert runner.invoke(app, [*way[:3], str(clean)]).exit_code == 0
    shas = lambda mm: [(s["file"], s["sha256"]) for s in mm["shards"]]  # noqa: E731
    assert shas(m) == shas(json.loads((clean / "manifest.json").read_text())) != shas(before)
    assert len(list(ShardSet(out).iter_frames())) == 8


def test_rerun_with_other_cameras_is_refused_naming_the_option(repo_root, tmp_path):
    out = tmp_path / "X"
    src = str(repo_root / "sample_data" / "nuscenes")
    base = ["ingest", src, "--out", str(out), "--scenes", "synth-0000"]
    assert runner.invoke(app, [*base, "--cameras", "CAM_FRONT_WIDE,CAM_REAR"]).exit_code == 0
    res = runner.invoke(app, base)
    assert res.exit_code == 2
    line = _one_line(res.output)
    assert "--cameras" in line and '["CAM_FRONT_WIDE", "CAM_REAR"]' in line and "null" in line
    res = runner.invoke(app, [*base, "--overwrite"])
    assert res.exit_code == 0, res.output
    assert len(ShardSet(out).camera_names) == 7
    # the same options again: a plain resume
    res = runner.invoke(app, base)
    assert res.exit_code == 0 and "resuming: 1 of 1 units already done" in res.output


@pytest.mark.parametrize("changed, option", [
    (dict(skip_bad=True), "--skip-bad"),
    (dict(max_shard_bytes=4096), "--max-shard-mb"),
    (dict(max_image_pixels=10_000), "--max-image-pixels"),
])
def test_each_output_option_is_in_the_fingerprint(tmp_path, changed, option):
    ingest(FakeSource(scenes=("a",)), tmp_path, IngestOptions(command="t"))
    with pytest.raises(TritoolError, match=option):
        ingest(FakeSource(scenes=("a",)), tmp_path, IngestOptions(command="t", **changed))
    m = ingest(FakeSource(scenes=("a",)), tmp_path, IngestOptions(command="t", overwrite=True, **changed))
    assert m["totals"]["frames"] == 3


def test_options_that_do_not_change_shards_still_resume(tmp_path):
    ingest(FakeSource(scenes=("a", "b")), tmp_path, IngestOptions(command="t"))
    src = FakeSource(scenes=("a", "b"))
    ingest(src, tmp_path, IngestOptions(command="t", workers=2, val_scenes=["b"], val_fraction=0.5))
    assert src.visited == []  # both units reused
    src = FakeSource(scenes=("a", "b"))
    ingest(src, tmp_path, IngestOptions(command="t", part=(2, 2)))
    assert src.visited == []


def test_changed_source_file_is_refused(repo_root, tmp_path):
    data = tmp_path / "nus"
    shutil.copytree(repo_root / "sample_data" / "nuscenes", data)
    out = tmp_path / "X"
    args = ["ingest", str(data), "--out", str(out), "--scenes", "synth-0000"]
    assert runner.invoke(app, args).exit_code == 0
    img = next((data / "samples" / "CAM_FRONT_WIDE").glob("*synth-0000*"))
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # same bytes, newer file
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "source files" in _one_line(res.output) and "changed" in res.output
    # a changed table is seen too (every scene reads it)
    assert runner.invoke(app, [*args, "--overwrite"]).exit_code == 0
    ego = data / "v1.0-synthetic" / "ego_pose.json"
    ego.write_text(ego.read_text() + "\n")
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "source files every unit reads, e.g. tables" in _one_line(res.output)


def test_fingerprint_difference_names_the_first_option():
    from tritool.store.parts import fingerprint_difference

    a = {"format": "f/1", "source_format": "nuscenes", "options": {"cameras": None, "sweeps": False}, "inputs": "x"}
    assert fingerprint_difference(a, dict(a)) is None
    assert "--sweeps" in fingerprint_difference(a, {**a, "options": {"cameras": None, "sweeps": True}})
    assert "source files" in fingerprint_difference(a, {**a, "inputs": "y"})
    assert fingerprint_difference(a, {**a, "inputs": "y"}, ignore=("inputs",)) is None
    assert "older tritool" in fingerprint_difference(None, a)
    # tuples and lists are the same JSON
    assert fingerprint_difference({"patch": [8, 8, 4]}, {"patch": (8, 8, 4)}) is None


def test_records_of_other_units_from_another_source_are_refused_too(tmp_path):
    """No unit id in common (nothing to 'resume'), but the folder holds another source's units."""
    ingest(FakeSource(scenes=("a",), n=2), tmp_path, IngestOptions(command="t"))
    with pytest.raises(TritoolError, match="another run's output.*--n"):
        ingest(FakeSource(scenes=("b",), n=3), tmp_path, IngestOptions(command="t"))
    m = ingest(FakeSource(scenes=("b",), n=3), tmp_path, IngestOptions(command="t", overwrite=True))
    assert m["units"] == ["b"] and not (tmp_path / "parts" / "a.json").exists()
    assert not list(tmp_path.glob("a-*.arrow"))  # the other run's shards went with its record


def test_read_part_checks_the_fingerprint(tmp_path):
    from tritool.jobs.ingest import unit_fingerprint

    src = FakeSource(scenes=("a",))
    ingest(src, tmp_path, IngestOptions(command="t"))
    fp = unit_fingerprint(src, src.units()[0], IngestOptions(command="t"))
    assert read_part(tmp_path, "a", fingerprint=fp)["unit"] == "a"
    with pytest.raises(TritoolError, match="--skip-bad"):
        read_part(tmp_path, "a", fingerprint={**fp, "skip_bad": True})
    assert read_part(tmp_path, "a", fingerprint={**fp, "skip_bad": True}, overwrite=True) is None
    assert not (tmp_path / "parts" / "a.json").exists() and not list(tmp_path.glob("a-*.arrow"))


def test_export_rerun_with_other_options_is_refused(sample_shards, tiny_run, tmp_path):
    out = tmp_path / "tok"
    args = ["export-tokens", str(tiny_run), "--data", str(sample_shards), "--out", str(out), "--cams", "2",
            "--split", "val"]
    assert runner.invoke(app, [*args, "--patch", "4,4,2"]).exit_code == 0
    res = runner.invoke(app, [*args, "--patch", "4,4,4"])
    assert res.exit_code == 2, res.output
    line = _one_line(res.output)
    assert "parts/tokens-synth-0001.json" in line and "--patch" in line and "[4, 4, 2]" in line
    res = runner.invoke(app, [*args, "--patch", "4,4,2", "--dtype", "float32"])
    assert res.exit_code == 2 and "--dtype" in _one_line(res.output)
    res = runner.invoke(app, [*args, "--patch", "4,4,4", "--overwrite"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "tokens_manifest.json").read_text())
    assert m["layout"]["patch"] == [4, 4, 4]
    rec = json.loads((out / "parts" / "tokens-synth-0001.json").read_text())
    assert rec["fingerprint"]["patch"] == [4, 4, 4] and rec["fingerprint"]["checkpoint_sha256"] == m["checkpoint_sha256"]


def test_export_from_another_checkpoint_is_refused(sample_shards, tiny_run, tmp_path):
    out = tmp_path / "tok"
    args = ["export-tokens", str(tiny_run), "--data", str(sample_shards), "--out", str(out), "--cams", "2",
            "--split", "val", "--patch", "4,4,2"]
    assert runner.invoke(app, args).exit_code == 0
    from tests.engine_fixtures import train_tiny

    other = train_tiny(sample_shards, tmp_path / "run2", steps=3, extra=['train.cams="2"'])
    res = runner.invoke(app, [args[0], str(other), *args[2:]])
    assert res.exit_code == 2 and "checkpoint (sha256)" in _one_line(res.output)


def test_another_sources_unit_of_the_same_name_is_worded_like_the_others(repo_root, tmp_path):
    """nuScenes synth-0000 then Waymo v2 synth-0000 (one unit id in both) said only "it was made with --format
    ...", where MCAP's synth-0000.mcap (another unit id) said "this folder holds another run's output"; now both
    (issue 22, small ones)."""
    out = tmp_path / "x"
    assert runner.invoke(app, ["ingest", str(repo_root / "sample_data" / "nuscenes"), "--out", str(out),
                               "--scenes", "synth-0000"]).exit_code == 0
    for source in ("waymo_v2", "mcap"):
        res = runner.invoke(app, ["ingest", str(repo_root / "sample_data" / source), "--out", str(out)])
        assert res.exit_code == 2, res.output
        line = _one_line(res.output)
        assert "parts/synth-0000.json: this folder holds another run's output ('synth-0000': it was made with " \
               '--format "nuscenes"' in line, line
        assert line.endswith("rerun with the same options, use another --out, or pass --overwrite to redo it")
