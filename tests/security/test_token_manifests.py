"""TokenDataset checks its manifest as frame readers check theirs (issue 22 item 4).

Before: a token manifest naming shard `/etc/hostname` or `../../other/tokens.arrow` was opened (the frame reader
refuses the same), a manifest missing `layout` or one that is `[]` gave a KeyError / TypeError, and a shard
listed twice gave every row twice."""

import json
import re
import shutil

import pytest
from typer.testing import CliRunner

from tritool.cli.app import app
from tritool.errors import TritoolError
from tritool.tokens.reader import TokenDataset

runner = CliRunner()


@pytest.fixture(scope="module")
def tokens(sample_shards, tiny_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("tok") / "tok"
    res = runner.invoke(app, ["export-tokens", str(tiny_run), "--data", str(sample_shards), "--out", str(out),
                              "--cams", "2", "--patch", "4,4,2"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture()
def copy(tokens, tmp_path):
    dst = tmp_path / "tok"
    shutil.copytree(tokens, dst)
    return dst


def _edit(root, edit):
    p = root / "tokens_manifest.json"
    m = json.loads(p.read_text())
    edit(m)
    p.write_text(json.dumps(m))
    return p


def test_the_export_reads_back(tokens):
    ds = TokenDataset(tokens)
    m = json.loads((tokens / "tokens_manifest.json").read_text())
    assert len(ds) == m["totals"]["frames"] == 16
    # the token manifest's scenes carry their real time span (it recorded 0 and 0)
    assert all(s["t_end_ns"] > s["t_start_ns"] > 0 for s in m["scenes"])


@pytest.mark.parametrize("name", ["/etc/hostname", "../../other/tokens.arrow", "a/../../x.arrow"])
def test_shard_paths_outside_the_folder_are_refused(copy, name):
    p = _edit(copy, lambda m: m["shards"][0].update(file=name))
    with pytest.raises(TritoolError, match="outside its folder") as e:
        TokenDataset(copy)
    assert str(e.value).startswith(f"{p}: manifest names token shard {name!r}")


def test_a_symlink_out_of_the_folder_is_refused(copy, tmp_path):
    m = json.loads((copy / "tokens_manifest.json").read_text())
    name = m["shards"][0]["file"]
    outside = tmp_path / "outside.arrow"
    shutil.move(copy / name, outside)
    (copy / name).symlink_to(outside)
    with pytest.raises(TritoolError, match="outside the shards folder"):
        TokenDataset(copy)


@pytest.mark.parametrize("text, message", [
    (b"[]", "manifest is JSON but not an object (list)"),
    (b"{", "manifest is not valid JSON"),
])
def test_a_manifest_that_is_not_an_object_is_one_line(copy, text, message):
    (copy / "tokens_manifest.json").write_bytes(text)
    with pytest.raises(TritoolError, match=re.escape(message)):
        TokenDataset(copy)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.pop("layout"), "at top level: 'layout' is a required property"),
    (lambda m: m["layout"].pop("counts"), "at layout: 'counts' is a required property"),
    (lambda m: m["shards"][0].pop("sha256"), "at shards/0: 'sha256' is a required property"),
    (lambda m: m.update(mode="fancy"), "at mode: 'fancy' is not one of"),
])
def test_the_manifest_is_validated_against_its_schema(copy, edit, message):
    p = _edit(copy, edit)
    with pytest.raises(TritoolError) as e:
        TokenDataset(copy)
    assert str(e.value).startswith(f"{p}: not a valid tritool-tokens manifest (schemas/tokens_manifest.schema.json) "
                                   f"{message}")


def test_a_layout_that_does_not_match_its_grid_is_refused(copy):
    _edit(copy, lambda m: m["layout"]["tokens"].pop())
    with pytest.raises(TritoolError, match="layout's tokens or counts are not those of its grid"):
        TokenDataset(copy)


def test_a_shard_listed_twice_is_refused(copy):
    _edit(copy, lambda m: m["shards"].append(dict(m["shards"][0])))
    with pytest.raises(TritoolError, match="manifest lists token shard file '.*' more than once"):
        TokenDataset(copy)


def test_a_corrupted_or_foreign_shard_is_refused(copy, sample_shards):
    m = json.loads((copy / "tokens_manifest.json").read_text())
    name = m["shards"][0]["file"]
    data = bytearray((copy / name).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / name).write_bytes(bytes(data))
    with pytest.raises(TritoolError, match=f"{name}: sha256 does not match the manifest"):
        TokenDataset(copy)
    # a frame shard in its place, its size and sha256 written into the manifest: refused by its Arrow schema
    frame = json.loads((sample_shards / "manifest.json").read_text())["shards"][0]
    shutil.copyfile(sample_shards / frame["file"], copy / name)
    _edit(copy, lambda m: m["shards"][0].update(bytes=frame["bytes"], sha256=frame["sha256"]))
    with pytest.raises(TritoolError, match="token shard's Arrow schema is not the one"):
        TokenDataset(copy)


def test_the_packaged_schema_is_the_committed_one(repo_root):
    from tritool.tokens.schema import SCHEMA_FILE

    assert SCHEMA_FILE.read_bytes() == (repo_root / "schemas" / "tokens_manifest.schema.json").read_bytes()
