"""A manifest cannot make tritool open files outside its folder (issue 15 item 10, manifest paths).

Before: a shard `file` of `../../etc/hostname` or `/etc/hostname` was opened (and reported as a broken
shard, or read if it was Arrow). merge-manifests wrote `../part/x.arrow` paths; it now needs the part folders
inside the merged folder."""

import json
import os

import pytest

from tests.data.fixtures import FakeSource
from tritool.jobs.ingest import IngestOptions, ingest, merge_manifests
from tritool.data.frame_shards import ShardSet
from tritool.errors import TritoolError


@pytest.fixture()
def shards(tmp_path):
    ingest(FakeSource(scenes=("a",), n=2), tmp_path / "s", IngestOptions(command="t"))
    return tmp_path / "s"


@pytest.mark.parametrize("name", ["../../etc/hostname", "/etc/hostname", "a/../../x.arrow", "./a-00000.arrow",
                                  "..", "c:/x.arrow", "a\\..\\..\\x.arrow"])
def test_shard_paths_outside_the_folder_are_refused_on_open(shards, name):
    m = json.loads((shards / "manifest.json").read_text())
    m["shards"][0]["file"] = name
    (shards / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(TritoolError, match=r"manifest names shard .*, outside its folder"):
        ShardSet(shards)


def test_a_symlink_out_of_the_folder_is_refused_when_opened(shards, tmp_path):
    m = json.loads((shards / "manifest.json").read_text())
    name = m["shards"][0]["file"]
    outside = tmp_path / "elsewhere.arrow"
    (shards / name).rename(outside)
    os.symlink(outside, shards / name)
    with pytest.raises(TritoolError, match="outside the shards folder"):
        list(ShardSet(shards).iter_frames())
    with pytest.raises(TritoolError, match="outside the shards folder"):
        list(ShardSet(shards, verify=False).iter_frames())
    # a symlink that stays inside is fine
    (shards / name).unlink()
    outside.rename(shards / "real.arrow")
    os.symlink("real.arrow", shards / name)
    assert len(list(ShardSet(shards).iter_frames())) == 2


def test_merge_needs_the_parts_inside_the_merged_folder(tmp_path):
    inside = []
    for k in (1, 2):
        d = tmp_path / "all" / f"part-{k}"
        ingest(FakeSource(scenes=("a", "b")), d, IngestOptions(part=(k, 2), command="t"))
        inside.append(d)
    outside = tmp_path / "part-x"
    ingest(FakeSource(scenes=("c",)), outside, IngestOptions(command="t"))
    with pytest.raises(TritoolError, match=r"part-x: is not inside --out .*put the part folders inside it"):
        merge_manifests([*inside, outside], tmp_path / "all", "t")
    assert not (tmp_path / "all" / "manifest.json").exists()
    m = merge_manifests(inside, tmp_path / "all", "t")
    assert all(s["file"].startswith(("part-1/", "part-2/")) for s in m["shards"])
    assert len(list(ShardSet(tmp_path / "all").iter_frames())) == 6
    # a merge never replaces an ingest's own manifest, nor a manifest that is not tritool's
    with pytest.raises(TritoolError, match="not the manifest of an earlier merge-manifests"):
        merge_manifests([inside[0] / "x"], inside[1], "t")
    m2 = merge_manifests(inside, tmp_path / "all", "t")  # an earlier merge is replaced
    assert m2["shards"] == m["shards"]
    # and ingest does not write into a merged folder (it would replace the merged manifest with its own)
    with pytest.raises(TritoolError, match="is the manifest of merge-manifests"):
        ingest(FakeSource(scenes=("d",)), tmp_path / "all", IngestOptions(command="t"))
