"""Nothing of anyone else's in --out is deleted or overwritten (issue 15 item 4, ingest side).

Before: ingest's stale-temp cleanup deleted every `.*.tmp` in --out (a user's own file; in ~ if pointed
there), ingest and export-tokens wrote into any folder, and a user's .arrow at a shard's name was replaced."""

import json

import pyarrow as pa
import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource, make_frame
from tritool.atomic import remove_stale_tmp, tmp_name
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.data.schema import FrameShardWriter
from tritool.errors import TritoolError

runner = CliRunner()


def test_cleanup_removes_only_tritool_temp_files(tmp_path):
    from tritool.atomic import is_tmp_name

    ingest(FakeSource(scenes=("a",)), tmp_path, IngestOptions(command="t"))
    mine = tmp_path / ".notes.tmp"
    mine.write_text("a user's file")
    stale = tmp_name(tmp_path / "a-00000.arrow")  # what a killed ingest leaves
    stale.write_bytes(b"half a shard")
    stale_part = tmp_name(tmp_path / "parts" / "b.json")
    stale_part.write_bytes(b"{")
    assert stale.name.startswith(".tritool-tmp-a-00000.arrow.") and is_tmp_name(stale.name)
    assert not is_tmp_name(".notes.tmp") and not is_tmp_name(".tritool-tmp-") and not is_tmp_name("x.tmp")
    ingest(FakeSource(scenes=("a",)), tmp_path, IngestOptions(command="t"))  # resume
    assert mine.read_text() == "a user's file"
    assert not stale.exists() and not stale_part.exists()
    assert remove_stale_tmp(tmp_path) == 0 and mine.exists()


def test_out_with_foreign_files_is_refused_and_untouched(repo_root, tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    (home / ".bashrc.tmp").write_text("x")
    (home / "thesis.tex").write_text("y")
    res = runner.invoke(app, ["ingest", str(repo_root / "sample_data" / "nuscenes"), "--out", str(home),
                              "--scenes", "synth-0000"])
    assert res.exit_code == 2, res.output
    assert "holds files tritool did not write (.bashrc.tmp, thesis.tex)" in res.output
    assert sorted(p.name for p in home.iterdir()) == [".bashrc.tmp", "thesis.tex"]
    # an --out that is a file, and a folder whose manifest.json is not tritool's
    res = runner.invoke(app, ["ingest", str(repo_root / "sample_data" / "nuscenes"), "--out", str(home / "thesis.tex")])
    assert res.exit_code == 2 and "exists and is not a folder" in res.output
    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.json").write_text('{"name": "my web app"}')
    with pytest.raises(TritoolError, match="not a tritool-frames manifest"):
        ingest(FakeSource(scenes=("a",)), other, IngestOptions(command="t"))
    assert [p.name for p in other.iterdir()] == ["manifest.json"]


def test_tritool_folders_are_accepted(tmp_path):
    # a finished ingest (manifest), and a killed one (only part records) resume; an empty folder is fine
    ingest(FakeSource(scenes=("a",)), tmp_path / "done", IngestOptions(command="t"))
    ingest(FakeSource(scenes=("a",)), tmp_path / "done", IngestOptions(command="t"))
    with pytest.raises(KeyboardInterrupt):
        ingest(FakeSource(scenes=("a", "b"), fail_scene="b", fail_after=1), tmp_path / "killed",
               IngestOptions(command="t"))
    assert not (tmp_path / "killed" / "manifest.json").exists()
    assert ingest(FakeSource(scenes=("a", "b")), tmp_path / "killed", IngestOptions(command="t"))["units"] == ["a", "b"]
    (tmp_path / "empty").mkdir()
    ingest(FakeSource(scenes=("a",)), tmp_path / "empty", IngestOptions(command="t"))


def test_a_users_arrow_in_the_way_is_not_overwritten(tmp_path):
    with pytest.raises(KeyboardInterrupt):  # a tritool folder: unit a done, b not
        ingest(FakeSource(scenes=("a", "b"), fail_scene="b", fail_after=1), tmp_path, IngestOptions(command="t"))
    theirs = tmp_path / "b-00000.arrow"
    table = pa.table({"x": [1, 2, 3]})
    with pa.OSFile(str(theirs), "wb") as f, pa.ipc.new_file(f, table.schema) as w:
        w.write_table(table)
    data = theirs.read_bytes()
    with pytest.raises(TritoolError, match="b-00000.arrow: exists and is not a tritool-frames shard; not overwriting"):
        ingest(FakeSource(scenes=("a", "b")), tmp_path, IngestOptions(command="t"))
    assert theirs.read_bytes() == data
    # a tritool shard there (what `kill -9` leaves of an earlier try of unit b) is replaced as before
    w = FrameShardWriter(tmp_path / "elsewhere", "b")
    w.write(make_frame("b", 7))
    (tmp_path / "elsewhere" / w.close()[0]["file"]).replace(theirs)
    m = ingest(FakeSource(scenes=("a", "b")), tmp_path, IngestOptions(command="t"))
    assert m["totals"]["frames"] == 6
    assert [f.frame_index for f in ShardSet(tmp_path).iter_frames(scenes=["b"])] == [0, 1, 2]


def test_export_tokens_refuses_a_foreign_out_before_any_work(tmp_path):
    out = tmp_path / "docs"
    out.mkdir()
    (out / "report.pdf").write_bytes(b"%PDF")
    res = runner.invoke(app, ["export-tokens", str(tmp_path / "no-run"), "--data", str(tmp_path / "no-data"),
                              "--out", str(out)])
    assert res.exit_code == 2 and "holds files tritool did not write (report.pdf)" in res.output, res.output
    assert [p.name for p in out.iterdir()] == ["report.pdf"]


def test_export_tokens_into_a_frame_shards_folder_is_refused(sample_shards, tiny_run, tmp_path):
    frames = tmp_path / "frames"
    ingest(FakeSource(scenes=("a",)), frames, IngestOptions(command="t"))
    before = sorted(p.name for p in frames.rglob("*"))
    res = runner.invoke(app, ["export-tokens", str(tiny_run), "--data", str(sample_shards), "--out", str(frames),
                              "--cams", "2", "--patch", "4,4,2"])
    assert res.exit_code == 2, res.output
    assert "another run's output" in res.output and '"tritool-frames/1"' in res.output
    assert sorted(p.name for p in frames.rglob("*")) == before
