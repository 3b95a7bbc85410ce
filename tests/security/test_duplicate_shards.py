"""A manifest that lists one shard twice, or two shards holding the same frames, is refused on open (issue 22
item 2).

Before: `fit` on a manifest listing a shard twice trained on doubled frames with exit 0 (only `inspect
--validate` noticed, through the repeated timestamps); eval-recon and export-tokens read it twice too."""

import json
import shutil

import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.errors import TritoolError

runner = CliRunner()


def _doubled(shards, tmp_path):
    copy = tmp_path / "shards"
    shutil.copytree(shards, copy)
    m = json.loads((copy / "manifest.json").read_text())
    m["shards"].append(dict(m["shards"][0]))
    m["totals"]["shards"] += 1
    m["totals"]["frames"] += m["shards"][0]["rows"]
    (copy / "manifest.json").write_text(json.dumps(m))
    return copy, m["shards"][0]["file"]


def _one_error(res) -> str:
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert res.exit_code == 2 and len(lines) == 1 and "Traceback" not in res.output, res.output
    return lines[0]


def test_fit_eval_and_export_refuse_a_shard_listed_twice(sample_shards, tiny_run, tmp_path):
    copy, name = _doubled(sample_shards, tmp_path)
    expected = f"manifest lists shard file '{name}' more than once"
    with pytest.raises(TritoolError, match=expected):
        ShardSet(copy)
    for args in (["fit", "--data", str(copy), "--out", str(tmp_path / "f"), "--steps", "1"],
                 ["eval-recon", str(tiny_run), "--data", str(copy), "--out", str(tmp_path / "e")],
                 ["export-tokens", str(tiny_run), "--data", str(copy), "--out", str(tmp_path / "t"), "--patch", "4,4,2"]):
        line = _one_error(runner.invoke(app, args))
        assert expected in line and "manifest.json" in line, line
    assert not any((tmp_path / d).exists() for d in ("f", "e", "t"))


def test_the_same_shard_under_another_name_is_refused(tmp_path):
    ingest(FakeSource(scenes=("a", "b"), n=2), tmp_path, IngestOptions(command="t"))
    m = json.loads((tmp_path / "manifest.json").read_text())
    shutil.copyfile(tmp_path / m["shards"][0]["file"], tmp_path / "copy.arrow")
    m["shards"].append({**m["shards"][0], "file": "copy.arrow"})
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(TritoolError, match=r"shard sha256 [0-9a-f]{12}\.\.\. \(a-00000.arrow, copy.arrow\) more than once"):
        ShardSet(tmp_path)


def test_two_shards_with_the_same_frames_are_refused_when_read(tmp_path):
    """Other bytes (one shard holds frames 0-2 of scene a, the other frames 0-1): caught by the row index."""
    ingest(FakeSource(scenes=("a",), n=3), tmp_path / "three", IngestOptions(command="t"))
    ingest(FakeSource(scenes=("a",), n=2), tmp_path / "two", IngestOptions(command="t"))
    m = json.loads((tmp_path / "three" / "manifest.json").read_text())
    extra = json.loads((tmp_path / "two" / "manifest.json").read_text())["shards"][0]
    shutil.copyfile(tmp_path / "two" / extra["file"], tmp_path / "three" / "other.arrow")
    m["shards"].append({**extra, "file": "other.arrow"})
    (tmp_path / "three" / "manifest.json").write_text(json.dumps(m))
    ds = ShardSet(tmp_path / "three")
    with pytest.raises(TritoolError, match=r"frame 0 of scene 'a' is in the shards twice \(shard 0 row 0 and shard 1 row 0"):
        ds.refs(split="all")
    with pytest.raises(TritoolError, match="in the shards twice"):
        ds.index()


def test_repeated_scene_or_unit_entries_are_refused(tmp_path):
    ingest(FakeSource(scenes=("a", "b"), n=2), tmp_path, IngestOptions(command="t"))
    path = tmp_path / "manifest.json"
    good = json.loads(path.read_text())
    for edit, needle in ((lambda m: m["scenes"].append(dict(m["scenes"][0])), "scene 'a'"),
                         (lambda m: m["units"].append("b"), "unit 'b'")):
        m = json.loads(json.dumps(good))
        edit(m)
        path.write_text(json.dumps(m))
        with pytest.raises(TritoolError, match=f"manifest lists {needle} more than once"):
            ShardSet(tmp_path)
