"""`tritool bench policy`: balanced scene splits, the quick benchmark end to end through the CLI (structure,
held-out bookkeeping, references, reuse of every stage), and that the triplane variants read the bytes
`tritool export-tokens` writes for the same frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch
from typer.testing import CliRunner

from tritool.bench.policy import PolicyBenchConfig, scene_splits
from tritool.cli.app import app
from tritool.synthetic.scenarios import PLANNING_SCENARIOS, scenario_of
from tritool.errors import TritoolError
from tritool.model.triplane import Triplane
from tritool.policy.variants import default_variants, get_variant, layout_of, sensor_inputs
from tritool.tokens.encode import token_arrays


def test_scene_splits_are_balanced_and_disjoint():
    scenes = [{"name": f"plan-{i:04d}", "scenario": scenario_of(i)} for i in range(40)]
    sp = scene_splits(scenes, heldout=10, val=5)
    assert sp["test"] == [f"plan-{i:04d}" for i in range(30, 40)] and sp["val"] == [f"plan-{i:04d}" for i in range(25, 30)]
    assert len(sp["train"]) == 25 and not set(sp["train"]) & (set(sp["val"]) | set(sp["test"]))
    of = {s["name"]: s["scenario"] for s in scenes}
    for part, each in (("test", 2), ("val", 1)):
        assert sorted(of[n] for n in sp[part]) == sorted(PLANNING_SCENARIOS * each)
    with pytest.raises(TritoolError, match="balanced"):
        scene_splits(scenes, heldout=7, val=5)
    with pytest.raises(TritoolError, match="balanced"):
        scene_splits(scenes, heldout=10, val=3)
    with pytest.raises(TritoolError):
        scene_splits(scenes, heldout=30, val=10)  # nothing left to train on


def test_bench_policy_quick_cli_and_export_bytes(tmp_path):
    """Smoke: the whole pipeline at CI size through the CLI (no metric claims); then export-tokens on the same
    shards and autoencoder: the benchmark's triplane tokens are the export's bytes for the same frames."""
    from tritool.policy.samples import Samples

    out = tmp_path / "r.json"
    work = tmp_path / "w"
    res = CliRunner().invoke(app, ["bench", "policy", "--quick", "--work", str(work), "--out", str(out),
                                   "--threads", "1"])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert out.with_suffix(".md").is_file() and out.with_suffix(".png").stat().st_size > 1000
    assert list(r["variants"]) == list(PolicyBenchConfig.quick(work).variants)
    assert set(default_variants()) <= set(r["variants"])
    train, val, test = r["scenes"]["train"], r["scenes"]["val"], r["scenes"]["test"]
    assert train and val and test and not (set(train) & set(test)) and not (set(val) & (set(train) | set(test)))
    assert r["scenes"]["autoencoder_trained_on"] == train
    assert set(r["references"]) == {"constant-velocity", "nearest-past", "nearest-past-hedge", "truth",
                                    "trajectory-tokens"}
    truth = r["references"]["truth"]["summary"]["all"]
    assert truth["ade@5s"]["mean"] == 0 and truth["collision"]["mean"] == 0
    assert r["anchors"]["scored_by_group"]["pre_started"] == 0  # no manoeuvre has begun by any t0
    for name, v in r["variants"].items():
        s = v["summary"]["vision"]
        assert {"ade@1s", "ade@3s", "ade@5s", "fde@5s", "minade@5s", "collision", "nll", "n"} <= set(s)
        assert s["ade@5s"]["lo"] <= s["ade@5s"]["mean"] <= s["ade@5s"]["hi"]
        assert {"constant-velocity", "nearest-past"} <= set(v["paired"]) and v["params"]["total"] > 0
        assert v["timing"]["total_ms"] > 0 and list(v["seeds"]) == ["0"]
    assert r["variants"]["patch-160"]["timing"]["ratio_vs_patch"] == pytest.approx(1.0)
    assert r["variants"]["past"]["params"]["mixer"] == 0
    for name in ("tri-8-8-8-half-no-past", "tri-8-8-8-half-ft"):  # ablations are paired with their base
        d = r["variants"][name]["paired"]["tri-8-8-8-half"]["vision"]["ade@5s"]
        assert d["lo"] <= d["mean"] <= d["hi"]
    mixers = {r["variants"][n]["params"]["mixer"] for n in r["variants"] if n != "past"}
    assert len(mixers) == 1  # the same token mixer for every sensor variant
    # a rerun reuses every stage (scenes, shards, autoencoder, anchors) and scores the same way
    res2 = CliRunner().invoke(app, ["bench", "policy", "--quick", "--work", str(work), "--out", str(tmp_path / "r2.json"),
                                    "--threads", "1"])
    assert res2.exit_code == 0, res2.output
    assert res2.output.count("reusing") == 4
    r2 = json.loads((tmp_path / "r2.json").read_text())
    assert r2["variants"]["tri-8-8-8-half"]["summary"] == r["variants"]["tri-8-8-8-half"]["summary"]
    bad = CliRunner().invoke(app, ["bench", "policy", "--quick", "--work", str(work), "--variants", "nope"])
    assert bad.exit_code == 2 and "unknown policy variant" in bad.output

    # the shipped format: export-tokens of the same run and shards, the variant's patch and halfplane
    doc = torch.load(r["paths"]["anchors"], map_location="cpu", weights_only=True)
    data = Samples(doc, {"train": train, "val": val, "test": test})
    v = get_variant("tri-8-8-8-half")
    layout = layout_of(v, data.grid, data.feat_dim)
    run = str(Path(r["paths"]["autoencoder"]).parent)
    tok_dir = tmp_path / "tok"
    ex = CliRunner().invoke(app, ["export-tokens", run, "--data", r["paths"]["shards"], "--out", str(tok_dir),
                                  "--patch", ",".join(map(str, layout.patch)), "--halfplane"])
    assert ex.exit_code == 0, ex.output
    manifest = json.loads((tok_dir / "tokens_manifest.json").read_text())
    exported = {}
    for sh in manifest["shards"]:
        for row in pa.ipc.open_file(str(tok_dir / sh["file"])).read_all().to_pylist():
            exported[(row["scene"], row["timestamp_ns"])] = row
    assert len(exported) == len(doc["scene"])  # only the anchor frames have images
    idx = torch.arange(len(doc["scene"]))
    ours = token_arrays(Triplane(*data.planes(idx)), None, layout, "continuous", "float16")
    reads = sensor_inputs(v, data, idx)  # what the variant's policy is fed
    for a, (scene, ts) in enumerate(zip(doc["scene"], doc["timestamp_ns"])):
        row = exported[(scene, int(ts))]
        for p in ("xy", "xz", "yz"):
            want = np.asarray(row[f"tokens_{p}"], dtype=np.float16)
            assert ours[p][a].reshape(-1).tobytes() == want.tobytes(), (scene, p)
            assert torch.equal(reads[p][a].reshape(-1), torch.from_numpy(want.astype(np.float32)))


def test_quick_config_round_trips():
    cfg = PolicyBenchConfig.quick(Path("/tmp/x"))
    assert PolicyBenchConfig.from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()
