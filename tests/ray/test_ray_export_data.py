"""export-tokens --engine ray (actor pool) against the local export, and the Ray Data readers (read_shards,
read_tokens, decode_frames) against ShardSet / TokenDataset / FrameDataset, on one tiny trained run."""

from __future__ import annotations

import json
import shutil
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.engine_fixtures import tiny_run_on_three_scenes
from tests.ray.test_ray_ingest import folder
from tritool.cli.app import app
from tritool.data.dataset import FrameDataset
from tritool.data.schema import FRAME_SCHEMA
from tritool.data.frame_shards import ShardSet
from tritool.errors import TritoolError
from tritool.tokens import TokenDataset


@pytest.fixture(scope="module")
def run_and_shards(tmp_path_factory):
    return tiny_run_on_three_scenes(tmp_path_factory, steps=2)


def export(run, shards, out, *extra):
    argv = sys.argv
    sys.argv = ["tritool", "export-tokens", *extra]  # the manifest's command line (CliRunner keeps sys.argv)
    try:
        r = CliRunner().invoke(app, ["export-tokens", str(run), "--data", str(shards), "--out", str(out),
                                     "--patch", "4,4,2", *extra])
    finally:
        sys.argv = argv
    assert r.exit_code == 0, r.output
    return json.loads((out / "tokens_manifest.json").read_text())


def test_ray_export_matches_local_and_resumes(ray_cluster, run_and_shards, tmp_path):
    run, shards = run_and_shards
    local = export(run, shards, tmp_path / "local")
    ray = export(run, shards, tmp_path / "ray", "--engine", "ray", "--workers", "2")
    a, b = folder(tmp_path / "local"), folder(tmp_path / "ray")
    assert sorted(a) == sorted(b) and len([n for n in a if n.endswith(".arrow")]) == 3
    same = lambda d: {n: v for n, v in d.items() if n != "tokens_manifest.json"}  # noqa: E731
    assert same(a) == same(b)  # token shards and part records, byte for byte
    assert local.pop("command") != ray.pop("command") and local == ray
    # resume: scene b's part record gone (its shard stays and is replaced): only b is exported again
    (tmp_path / "ray" / "parts" / "tokens-b.json").unlink()
    export(run, shards, tmp_path / "ray", "--engine", "ray", "--workers", "2")
    assert same(folder(tmp_path / "ray")) == same(a)

    # read_tokens: one export, and the --part 1/2 and 2/2 folders read as one dataset
    import tritool.ray

    td = TokenDataset(tmp_path / "local")
    ds = tritool.ray.read_tokens(tmp_path / "local")
    assert ds.count() == len(td) == 6 and ds.schema().base_schema.equals(td._schema)
    for k in (1, 2):
        export(run, shards, tmp_path / f"p{k}", "--part", f"{k}/2")
    both = tritool.ray.read_tokens([tmp_path / "p1", tmp_path / "p2"], columns=["scene", "frame_index"])
    assert sorted((r["scene"], r["frame_index"]) for r in both.take_all()) == \
        sorted((r["scene"], r["frame_index"]) for r in tritool.ray.read_tokens(tmp_path / "local").take_all())
    with pytest.raises(TritoolError, match="scene 'a' is in"):
        tritool.ray.read_tokens([tmp_path / "p1", tmp_path / "local"])


def test_read_shards_rows_and_schema_match_shardset(ray_cluster, run_and_shards, tmp_path):
    import tritool.ray

    _, shards = run_and_shards
    ss = ShardSet(shards)
    for split in ("all", "train", "val"):
        ds = tritool.ray.read_shards(shards, split=split)
        rows = sorted(ds.take_all(), key=lambda r: (r["scene"], r["frame_index"]))  # Ray Data's order is free
        refs = sorted(ss.refs(split), key=lambda r: (r.scene, r.frame_index))
        assert [(r["scene"], r["frame_index"]) for r in rows] == [(r.scene, r.frame_index) for r in refs]
        assert rows == [ss.read_row(r) for r in refs]  # every column, nested cameras included
    assert ds.schema().base_schema.equals(FRAME_SCHEMA)
    assert tritool.ray.read_shards(shards, columns=["scene"]).schema().names == ["scene"]
    with pytest.raises(TritoolError, match="not in the shards"):
        tritool.ray.read_shards(shards, columns=["image"])
    # a shard changed after ingest (same size): its read task refuses it, naming it (sha256 check on)
    bad = tmp_path / "bad"
    shutil.copytree(shards, bad)
    name = ss.manifest["shards"][0]["file"]
    data = bytearray((bad / name).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / name).write_bytes(bytes(data))
    with pytest.raises(TritoolError, match="sha256 does not match") as e:
        tritool.ray.read_shards(bad).take_all()  # (count() reads nothing: the manifest's row counts)
    assert name in str(e.value)


def test_decode_frames_is_the_loaders_path(ray_cluster, run_and_shards):
    """map_batches(decode_frames) gives exactly FrameDataset's items, and feeds iter_torch_batches."""
    import tritool.ray

    _, shards = run_and_shards
    ss = ShardSet(shards)
    cams = ss.camera_names
    frames = tritool.ray.read_shards(shards, split="train").map_batches(
        tritool.ray.decode_frames, batch_format="pyarrow", batch_size=3,
        fn_kwargs={"cameras": cams, "image_hw": (8, 12)})
    expected = FrameDataset(shards, split="train", cameras=cams, image_hw=(8, 12))
    got = sorted(frames.take_all(), key=lambda r: (r["scene"], r["frame_index"]))
    assert len(got) == len(expected) == 4
    for row, item in zip(got, sorted(expected, key=lambda it: (it["scene"], it["frame_index"]))):
        for k in ("images", "K", "T_ego_cam", "T_world_ego"):
            assert np.array_equal(row[k], item[k].numpy()), k
        assert (row["scene"], row["frame_index"]) == (item["scene"], item["frame_index"])
    batches = list(frames.select_columns(["images", "K", "T_ego_cam"]).iter_torch_batches(batch_size=4))
    assert [tuple(b["images"].shape) for b in batches] == [(4, len(cams), 3, 8, 12)]


def test_gpus_per_actor_beyond_the_cluster_is_refused(ray_cluster, run_and_shards, tmp_path):
    """A num_gpus actor on a cluster without GPUs would wait forever, silently: one line instead, no output."""
    run, shards = run_and_shards
    r = CliRunner().invoke(app, ["export-tokens", str(run), "--data", str(shards), "--out", str(tmp_path / "t"),
                                 "--patch", "4,4,2", "--engine", "ray", "--gpus-per-actor", "1", "--device", "cuda"])
    assert r.exit_code == 2 and "--gpus-per-actor 1: the Ray cluster has 0 GPU(s)" in r.output, r.output
    assert not (tmp_path / "t").exists()
