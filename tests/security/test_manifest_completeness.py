"""A manifest never forgets finished work (issue 22 item 1).

Before: `ingest S --out c --part 1/2 && ingest S --out c --part 2/2` both exited 0 and the manifest listed the
second part's 6 of 12 scenes (the first part's shards and part records were still there); `export-tokens
--split val` onto a full token folder left a manifest of the val scenes only; a second merge-manifests into the
same folder kept only the folders it was given. Now every finished unit in the folder that is still valid is
listed (its source files unchanged, its shards at their sizes); a stale one is refused in one line."""

import json
import os
import shutil

from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet

runner = CliRunner()


def _manifest(folder, name="manifest.json") -> dict:
    return json.loads((folder / name).read_text())


def _one_line(output: str) -> str:
    lines = [ln for ln in output.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, output
    return lines[0]


def test_sequential_part_runs_into_one_folder_list_every_unit(tmp_path):
    src = FakeSource(scenes=("a", "b", "c", "d", "e"), n=2)
    ingest(src, tmp_path, IngestOptions(part=(1, 2), command="t"))
    assert _manifest(tmp_path)["units"] == ["a", "c", "e"]
    m = ingest(FakeSource(scenes=("a", "b", "c", "d", "e"), n=2), tmp_path, IngestOptions(part=(2, 2), command="t"))
    assert m["units"] == ["a", "b", "c", "d", "e"] and m["totals"]["frames"] == 10
    assert [s["name"] for s in m["scenes"]] == ["a", "b", "c", "d", "e"]
    assert len(list(ShardSet(tmp_path).iter_frames())) == 10
    # A unit whose shards are gone is not finished work: left out (its own part's rerun redoes it).
    (tmp_path / m["shards"][0]["file"]).unlink()
    m = ingest(FakeSource(scenes=("a", "b", "c", "d", "e"), n=2), tmp_path, IngestOptions(part=(2, 2), command="t"))
    assert m["units"] == ["b", "c", "d", "e"]


def test_part_runs_from_the_cli_list_all_twelve_scenes(repo_root, tmp_path):
    out = tmp_path / "c"
    base = ["ingest", str(repo_root / "sample_data" / "nuscenes"), "--out", str(out)]
    assert runner.invoke(app, [*base, "--part", "1/2"]).exit_code == 0
    res = runner.invoke(app, [*base, "--part", "2/2"])
    assert res.exit_code == 0, res.output
    m = _manifest(out)
    assert len(m["scenes"]) == 12 and m["totals"]["frames"] == 96 and "6 finished unit(s)" in res.output
    assert sorted(s["file"] for s in m["shards"]) == sorted(p.name for p in out.glob("*.arrow"))


def test_other_scenes_keep_the_earlier_ones_and_a_changed_one_is_refused(repo_root, tmp_path):
    src = tmp_path / "nus"
    shutil.copytree(repo_root / "sample_data" / "nuscenes", src)
    out = tmp_path / "c"
    base = ["ingest", str(src), "--out", str(out)]
    assert runner.invoke(app, [*base, "--scenes", "synth-0000"]).exit_code == 0
    res = runner.invoke(app, [*base, "--scenes", "synth-0001"])
    assert res.exit_code == 0, res.output
    assert [s["name"] for s in _manifest(out)["scenes"]] == ["synth-0000", "synth-0001"]
    # synth-0000's record names its files, so a run that does not select it still sees one change
    rec = json.loads((out / "parts" / "synth-0000.json").read_text())
    image = src / rec["input_files"][0]
    os.utime(image, ns=(image.stat().st_atime_ns, image.stat().st_mtime_ns + 10**9))
    before = _manifest(out)
    res = runner.invoke(app, [*base, "--scenes", "synth-0001"])
    assert res.exit_code == 2, res.output
    line = _one_line(res.output)
    assert "parts/synth-0000.json" in line and "source files" in line and "--overwrite" in line
    assert _manifest(out) == before
    res = runner.invoke(app, [*base, "--scenes", "synth-0001", "--overwrite"])  # drops the stale unit
    assert res.exit_code == 0, res.output
    assert _manifest(out)["units"] == ["synth-0001"] and not (out / "parts" / "synth-0000.json").exists()


def test_export_of_one_split_onto_a_full_token_folder_keeps_the_rest(sample_shards, tiny_run, tmp_path):
    out = tmp_path / "tok"
    args = ["export-tokens", str(tiny_run), "--data", str(sample_shards), "--out", str(out), "--cams", "2",
            "--patch", "4,4,2"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    full = _manifest(out, "tokens_manifest.json")
    res = runner.invoke(app, [*args, "--split", "val"])
    assert res.exit_code == 0, res.output
    m = _manifest(out, "tokens_manifest.json")
    assert [s["name"] for s in m["scenes"]] == ["synth-0000", "synth-0001"] and m["split"] == "all"
    assert m["shards"] == full["shards"] and m["totals"] == full["totals"]
    assert set(m["trajectory"]["tolerance_ns"]) == {"synth-0000", "synth-0001"}


def test_a_second_merge_keeps_the_earlier_merges_folders(tmp_path):
    for k, scenes in ((1, ("a", "b")), (2, ("c",)), (3, ("d",))):
        ingest(FakeSource(scenes=scenes, n=2), tmp_path / f"part-{k}", IngestOptions(command="t"))
    base = ["merge-manifests", "--out", str(tmp_path)]
    assert runner.invoke(app, [*base, str(tmp_path / "part-1"), str(tmp_path / "part-2")]).exit_code == 0
    res = runner.invoke(app, [*base, str(tmp_path / "part-3")])
    assert res.exit_code == 0, res.output
    m = _manifest(tmp_path)
    assert m["units"] == ["a", "b", "c", "d"] and "kept part-1, part-2" in res.output
    assert len(list(ShardSet(tmp_path).iter_frames())) == 8
    shutil.rmtree(tmp_path / "part-1")  # a folder deleted is dropped
    assert runner.invoke(app, [*base, str(tmp_path / "part-3")]).exit_code == 0
    assert _manifest(tmp_path)["units"] == ["c", "d"]
