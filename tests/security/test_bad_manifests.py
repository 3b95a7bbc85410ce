"""Malformed manifests and shards are one line naming the file (issue 15 item 8, manifest/Arrow parts).

Before: a manifest that is valid JSON but lacks a shard's `file` or the `rig` was a KeyError traceback
(exit 1), and a flipped byte in a shard's Arrow metadata (a field name) a UnicodeDecodeError."""

import json
import re
import shutil

import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.frame_shards import ShardSet
from tritool.errors import TritoolError

runner = CliRunner()


@pytest.fixture()
def shards(tmp_path):
    ingest(FakeSource(scenes=("a", "b"), n=2), tmp_path / "s", IngestOptions(command="t"))
    return tmp_path / "s"


def _edit_manifest(root, edit) -> None:
    m = json.loads((root / "manifest.json").read_text())
    edit(m)
    (root / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["shards"][0].pop("file"), "at shards/0: 'file' is a required property"),
    (lambda m: m.pop("rig"), "at top level: 'rig' is a required property"),
    (lambda m: m["shards"][1].update(rows="many"), "at shards/1/rows: 'many' is not of type 'integer'"),
    (lambda m: m["rig"][0].update(K=[1, 2]), "at rig/0/K: [1, 2] is too short"),
    (lambda m: m["scenes"][0].update(split="test"), "at scenes/0/split: 'test' is not one of ['train', 'val']"),
])
def test_manifest_is_validated_against_its_schema_on_open(shards, edit, message):
    _edit_manifest(shards, edit)
    with pytest.raises(TritoolError) as e:
        ShardSet(shards)
    assert str(e.value) == f"{shards / 'manifest.json'}: not a valid tritool-frames manifest " \
                           f"(schemas/manifest.schema.json) {message}"
    res = runner.invoke(app, ["inspect", str(shards)])
    assert res.exit_code == 2 and "Traceback" not in res.output and message in res.output


@pytest.mark.parametrize("text, message", [
    (b"[1, 2]", "manifest is JSON but not an object (list)"),
    (b"\xff\xfe{}", "manifest is not valid JSON"),
    (b"[" * 100_000 + b"]" * 100_000, "manifest is not valid JSON"),
])
def test_manifest_that_is_not_an_object_is_one_line(shards, text, message):
    (shards / "manifest.json").write_bytes(text)
    with pytest.raises(TritoolError, match=re.escape(message)):
        ShardSet(shards)


def test_packaged_schema_is_the_committed_one(repo_root):
    from tritool.data.frame_shards import MANIFEST_SCHEMA_FILE

    assert MANIFEST_SCHEMA_FILE.read_bytes() == (repo_root / "schemas" / "manifest.schema.json").read_bytes()


@pytest.mark.parametrize("needle", [b"image_format", b"timestamp_ns", b"CAM_FRONT"])
def test_flipped_byte_in_arrow_metadata_is_one_line_even_unverified(shards, needle):
    """A field name (footer schema) or a string value with a byte that is not UTF-8. Verified (the default),
    the sha256 catches it first; with --no-verify it is still one line naming the shard."""
    name = json.loads((shards / "manifest.json").read_text())["shards"][0]["file"]
    data = bytearray((shards / name).read_bytes())
    i = data.rfind(needle) if needle != b"CAM_FRONT" else data.find(needle)
    data[i + 1] = 0xFF
    (shards / name).write_bytes(bytes(data))
    with pytest.raises(TritoolError, match=f"{name}: sha256 does not match the manifest"):
        list(ShardSet(shards).iter_frames())
    with pytest.raises(TritoolError, match=rf"{name}(#row\d+)?: (shard's Arrow schema is not tritool-frames version 1"
                                           r"|cannot read row \(UnicodeDecodeError)"):
        list(ShardSet(shards, verify=False).iter_frames())


def test_eval_recon_no_verify_on_a_flipped_field_name_is_one_line(sample_shards, tiny_run, tmp_path):
    root = tmp_path / "s"
    shutil.copytree(sample_shards, root)
    for s in json.loads((root / "manifest.json").read_text())["shards"]:
        data = bytearray((root / s["file"]).read_bytes())
        data[data.rfind(b"timestamp_ns") + 1] = 0xFF
        (root / s["file"]).write_bytes(bytes(data))
    res = runner.invoke(app, ["eval-recon", str(tiny_run), "--data", str(root), "--cams", "2", "--no-verify",
                              "--out", str(tmp_path / "e")])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and "shard's Arrow schema is not tritool-frames version 1" in res.output
