"""fit, eval-recon and export-tokens notice a corrupted shard (issue 15 item 7).

Before: a flipped byte inside a shard (here: one of a frame's pose values, which decodes fine and is simply
wrong) was caught by `inspect --validate` only; fit, eval-recon and export-tokens exited 0 and the token
manifest recorded the clean source manifest's hash."""

import json
import shutil
import struct

import pyarrow as pa
import pytest
from typer.testing import CliRunner

from tests.engine_fixtures import TINY
from tritool.cli.app import app
from tritool.data import frame_shards as shards_mod
from tritool.data.frame_shards import ShardSet
from tritool.errors import TritoolError

runner = CliRunner()


def _flip_a_pose(root) -> str:
    """Flip the exponent byte of frame 3's ego x position in synth-0000's shard; returns the shard's name."""
    m = json.loads((root / "manifest.json").read_text())
    name = next(s["file"] for s in m["shards"] if s["scenes"] == ["synth-0000"])
    path = root / name
    row = pa.ipc.open_file(str(path)).get_batch(3).to_pylist()[0]
    pattern = struct.pack("<d", row["T_world_ego"][3])
    data = bytearray(path.read_bytes())
    at = data.index(pattern)
    data[at + 7] ^= 0x40
    path.write_bytes(bytes(data))
    return name


@pytest.fixture()
def corrupt(sample_shards, tmp_path):
    root = tmp_path / "corrupt"
    shutil.copytree(sample_shards, root)
    return root, _flip_a_pose(root)


def _error(output: str) -> str:
    lines = [l for l in output.splitlines() if l.startswith("error:")]
    assert len(lines) == 1, output
    return lines[0]


def _refused(output: str, shard: str) -> None:
    line = _error(output)
    assert shard in line and "sha256 does not match the manifest" in line and "--no-verify" in line, line


def test_fit_refuses_a_corrupted_shard(corrupt, tmp_path):
    root, shard = corrupt
    sets = [a for kv in TINY for a in ("--set", kv)]
    res = runner.invoke(app, ["fit", "--data", str(root), "--out", str(tmp_path / "run"), "--steps", "1",
                              "--cams", "2", *sets])
    assert res.exit_code == 2, res.output
    _refused(res.output, shard)
    assert not (tmp_path / "run" / "model.pt").exists()


def test_eval_recon_refuses_a_corrupted_shard(corrupt, tiny_run, tmp_path):
    root, shard = corrupt
    res = runner.invoke(app, ["eval-recon", str(tiny_run), "--data", str(root), "--cams", "2",
                              "--out", str(tmp_path / "eval")])
    assert res.exit_code == 2, res.output
    _refused(res.output, shard)


def test_export_tokens_refuses_a_corrupted_shard_and_records_no_clean_hash(corrupt, tiny_run, tmp_path):
    root, shard = corrupt
    args = ["export-tokens", str(tiny_run), "--data", str(root), "--cams", "2", "--patch", "4,4,2"]
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "tok")])
    assert res.exit_code == 2, res.output
    _refused(res.output, shard)
    assert not (tmp_path / "tok").exists()
    # --no-verify: the user said so, and the token manifest says so too
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "tok2"), "--no-verify"])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "tok2" / "tokens_manifest.json").read_text())
    assert m["source_shards_verified"] is False


def test_clean_shards_are_verified_once_per_process(sample_shards, tmp_path, monkeypatch):
    root = tmp_path / "s"
    shutil.copytree(sample_shards, root)
    calls = []
    real = shards_mod.sha256_file
    monkeypatch.setattr(shards_mod, "sha256_file", lambda p, *a: calls.append(p.name) or real(p, *a))
    ds = ShardSet(root)
    val = ds.refs(split="val")  # opens (and checks) only the held-out scene's shard
    assert calls == [f for f in (s["file"] for s in ds.manifest["shards"]) if f.startswith("synth-0001")]
    list(ds.iter_frames())
    list(ShardSet(root).iter_frames())  # a second set over the same files: nothing hashed again
    assert sorted(calls) == sorted(s["file"] for s in ds.manifest["shards"]) and len(val) == 8
    # a shard rewritten since (new mtime) is checked again, and caught
    _flip_a_pose(root)
    with pytest.raises(TritoolError, match="synth-0000-00000.arrow: sha256 does not match the manifest"):
        list(ShardSet(root).iter_frames(scenes=["synth-0000"]))
    assert len(list(ShardSet(root, verify=False).iter_frames(scenes=["synth-0000"]))) == 8


def test_a_truncated_shard_is_refused_by_size_before_hashing(sample_shards, tmp_path):
    root = tmp_path / "s"
    shutil.copytree(sample_shards, root)
    name = json.loads((root / "manifest.json").read_text())["shards"][0]["file"]
    data = (root / name).read_bytes()
    (root / name).write_bytes(data[:-10])
    with pytest.raises(TritoolError, match=f"{name}: shard is {len(data) - 10} bytes, the manifest says {len(data)}"):
        list(ShardSet(root).iter_frames())
