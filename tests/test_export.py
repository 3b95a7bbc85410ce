"""export-tokens: token shards readable by plain pyarrow, layout/marker, trajectories vs the generator, errors."""

import json

import numpy as np
import pyarrow as pa
import pytest
import torch
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tests.engine_fixtures import train_tiny
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.sources import open_source
from tritool.geometry.se3 import invert_T, yaw_of
from tritool.tokens import TokenDataset, TriplaneTokenizer
from tritool.tokens.patchify import TokenLayout

runner = CliRunner()


@pytest.fixture(scope="module")
def synth(repo_root, tmp_path_factory):
    """The bundled synthetic scene synth-0000 (known ego motion) and a tiny run trained on it."""
    shards = tmp_path_factory.mktemp("sshards")
    ingest(open_source(repo_root / "sample_data" / "nuscenes", "nuscenes", dict(scenes=["synth-0000", "synth-0001"])),
           shards, IngestOptions(val_scenes=["synth-0001"], command="t"))
    run = train_tiny(shards, tmp_path_factory.mktemp("srun") / "r", steps=2, extra=["train.cams=\"2\""])
    return shards, run


def test_export_continuous_and_trajectory_matches_generator(synth, tmp_path):
    from tritool.synthetic.scene import make_scene

    shards, run = synth
    out = tmp_path / "tok"
    res = runner.invoke(app, ["export-tokens", str(run), "--data", str(shards), "--out", str(out), "--patch", "4,4,2",
                              "--halfplane", "--split", "train", "--cams", "2", "--dtype", "float32",
                              "--past-s", "0.3", "--future-s", "0.4"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "tokens_manifest.json").read_text())
    layout = TokenLayout((8, 8, 4), (4, 4, 2), True, 8)
    assert m["layout"]["counts"] == {"xy": 2, "xz": 2, "yz": 4} == layout.counts()
    assert m["layout"]["tokens"] == [list(t) for t in layout.table()]
    assert m["trajectory"]["past_steps"] == 3 and m["trajectory"]["future_steps"] == 4
    # the tokenizer's own scenes travel with the tokens (a policy must know which scenes it saw)
    assert m["autoencoder_train_scenes"] == ["synth-0000"] and m["autoencoder_heldout_scenes"] == ["synth-0001"]
    table = pa.ipc.open_file(str(out / m["shards"][0]["file"])).read_all()  # plain pyarrow
    assert table.num_rows == 8 and table.column("scene")[0].as_py() == "synth-0000"
    assert len(table.column("tokens_xy")[0].as_py()) == 2 * 8 * 4 * 4

    # trajectory of frame 5 against the analytic ego motion of the generator (seed 0)
    traj = make_scene(0, "synth-0000").trajectory
    row = table.slice(5, 1).to_pylist()[0]
    now = traj.T_world_ego_at_ns(row["timestamp_ns"])
    ts = table.column("timestamp_ns").to_pylist()
    xy = np.asarray(row["traj_xy"]).reshape(-1, 2)
    for k, valid in enumerate(row["traj_valid"]):
        j = 5 - 3 + k
        assert valid == (0 <= j < 8)
        if valid:
            T = invert_T(now) @ traj.T_world_ego_at_ns(ts[j])
            np.testing.assert_allclose(xy[k], T[:2, 3], atol=1e-6)
            assert row["traj_yaw"][k] == pytest.approx(yaw_of(T), abs=1e-6)
    assert row["traj_valid"] == [True] * 6 + [False] * 2  # frames 2..7 exist, 8 and 9 do not

    # downstream loader + reference tokenizer
    ds = TokenDataset(out)
    tokens, positions, tr = ds[5]
    assert tokens["xy"].shape == (2, 128) and positions.shape == (8, 3) and tr["xy"].shape == (8, 2)
    tok = TriplaneTokenizer(layout, d_ar=16)
    batch = {p: v[None] for p, v in tokens.items()}
    assert tok(batch).shape == (1, 8, 16)


def test_export_resumes_and_bad_inputs(synth, tmp_path):
    shards, run = synth
    out = tmp_path / "tok"
    args = ["export-tokens", str(run), "--data", str(shards), "--out", str(out), "--patch", "4,4,2", "--cams", "2"]
    assert runner.invoke(app, args).exit_code == 0
    m1 = json.loads((out / "tokens_manifest.json").read_text())
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("*.arrow")}
    assert runner.invoke(app, args).exit_code == 0  # rerun: skips finished scenes
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.arrow")} == mtimes
    assert json.loads((out / "tokens_manifest.json").read_text())["shards"] == m1["shards"]

    res = runner.invoke(app, [*args[:5], str(tmp_path / "b1"), "--patch", "3,4,2"])
    assert res.exit_code == 2 and "does not divide" in res.output and not (tmp_path / "b1").exists()
    res = runner.invoke(app, [*args[:5], str(tmp_path / "b2"), "--patch", "4,4,2", "--mode", "discrete"])
    assert res.exit_code == 2 and "trained with FSQ" in res.output and not (tmp_path / "b2").exists()
    missing = json.loads((shards / "manifest.json").read_text())["shards"][0]["file"]
    (shards / missing).rename(shards / (missing + ".away"))
    try:
        res = runner.invoke(app, [*args[:5], str(tmp_path / "b3"), "--patch", "4,4,2"])
        assert res.exit_code == 2 and "missing" in res.output and missing in res.output
        assert not (tmp_path / "b3").exists()
    finally:
        (shards / (missing + ".away")).rename(shards / missing)


def test_export_with_two_workers_matches_one(synth, tmp_path):
    """--workers 2 runs torch in a process pool (spawned: forked after torch's OpenMP threads ran, the
    workers hung); its shards equal the single-process ones byte for byte. The pool runs in a subprocess with a
    timeout, so a hang fails instead of stalling the suite; the single-process export runs here (it has no pool
    to hang). Both with 2 OpenMP threads (the suite runs with 1): the hang needs a multi-threaded pool, and the
    bytes depend on the thread count."""
    import os
    import subprocess
    import sys

    from tritool.engine.config import get_fit_preset, override_fit
    from tritool.engine.train import fit

    shards, _ = synth
    # a cpu-small-size model: the tiny test model's load runs no OpenMP-parallel op, so fork never hung on it
    run = tmp_path / "run"
    fit(shards, run, override_fit(get_fit_preset("cpu-small"), ["train.steps=1", 'train.cams="2"',
                                                               "train.num_workers=0"]))
    outs = {w: tmp_path / f"tok{w}" for w in (1, 2)}
    args = {w: ["export-tokens", str(run), "--data", str(shards), "--out", str(outs[w]), "--patch", "8,8,4",
                "--cams", "2", "--split", "all", "--workers", str(w), "--loader-workers", "0"] for w in (1, 2)}
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        res = runner.invoke(app, args[1])
    finally:
        torch.set_num_threads(threads)
    assert res.exit_code == 0, res.output
    p = subprocess.run([sys.executable, "-m", "tritool", *args[2]], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "OMP_NUM_THREADS": "2"})
    assert p.returncode == 0, p.stdout + p.stderr
    files = sorted(p.name for p in outs[1].glob("*.arrow"))
    assert len(files) == 2  # two scenes, so the pool really ran
    assert files == sorted(p.name for p in outs[2].glob("*.arrow"))
    for name in files:
        assert (outs[1] / name).read_bytes() == (outs[2] / name).read_bytes()


def test_discrete_tokens_from_an_fsq_model(tmp_path):
    shards = tmp_path / "s"
    ingest(FakeSource(scenes=("a",), n=2), shards, IngestOptions(command="t"))
    run = train_tiny(shards, tmp_path / "r", steps=2, extra=["fsq_levels=[5,3]"])
    out = tmp_path / "tok"
    res = runner.invoke(app, ["export-tokens", str(run), "--data", str(shards), "--out", str(out), "--patch", "4,4,2",
                              "--mode", "discrete"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "tokens_manifest.json").read_text())
    assert m["fsq"]["levels"] == [5, 3] and m["dtype"] == "int32"
    tokens, _, _ = TokenDataset(out)[1]
    assert tokens["xy"].shape == (4, 16) and tokens["xy"].dtype == torch.int64
    assert int(tokens["xy"].min()) >= 0 and int(tokens["xy"].max()) < 15


def test_readme_waypoint_example_trains_on_exported_tokens(synth, tmp_path, repo_root, capsys):
    import importlib.util

    shards, run = synth
    out = tmp_path / "tok"
    assert runner.invoke(app, ["export-tokens", str(run), "--data", str(shards), "--out", str(out), "--patch", "4,4,2",
                               "--cams", "2", "--split", "val"]).exit_code == 0
    spec = importlib.util.spec_from_file_location("train_waypoints", repo_root / "examples" / "train_waypoints.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main([str(out), "--steps", "3"])
    lines = [l for l in capsys.readouterr().out.splitlines() if l.startswith("step")]
    assert len(lines) == 1 and "waypoint L1" in lines[0]


class TimedSource(FakeSource):
    """Scenes of FakeSource frames at given times (s) and x positions (m): scene -> [(t, x), ...]."""

    def __init__(self, scenes: dict):
        super().__init__(scenes=tuple(scenes), n=0)
        self.timed = scenes

    def frames(self, unit):
        from tests.data.fixtures import make_frame
        from tritool.geometry.se3 import make_T

        t0 = 1_700_000_000_000_000_000
        for i, (t, x) in enumerate(self.timed[unit.id]):
            f = make_frame(unit.id, i)
            f.timestamp_ns = t0 + round(t * 1000) * 1_000_000
            for k, c in enumerate(f.cameras):
                c.timestamp_ns = f.timestamp_ns + k * 1000
            f.T_world_ego = make_T(np.eye(3), [x, 0.0, 0.0])
            yield f


@pytest.fixture(scope="module")
def timed(tmp_path_factory):
    """'gap': 10 Hz with the 0.4 s frame dropped, x = 10 t^2; 'fast': 20 Hz at 5 m/s; and a tiny run."""
    shards = tmp_path_factory.mktemp("tshards")
    gap = [(t, 10 * t * t) for t in (0.0, 0.1, 0.2, 0.3, 0.5, 0.6, 0.7, 0.8)]
    fast = [(i * 0.05, 0.25 * i) for i in range(16)]
    ingest(TimedSource({"fast": fast, "gap": gap}), shards, IngestOptions(val_scenes=["fast"], command="t"))
    return shards, train_tiny(shards, tmp_path_factory.mktemp("trun") / "r", steps=1), dict(gap=gap, fast=fast)


def _rows(out, scene):
    m = json.loads((out / "tokens_manifest.json").read_text())
    files = [s["file"] for s in m["shards"] if s["file"].startswith(f"tokens-{scene}")]
    return m, pa.ipc.open_file(str(out / files[0])).read_all().to_pylist()


def test_export_samples_trajectories_in_time(timed, tmp_path):
    """Waypoints at t0 + k * 0.1 s whatever the frames: after a dropped frame the next waypoint is the 0.5 s
    frame (frame counting took the 0.6 s one), the one in the gap is interpolated; a 20 Hz scene gives
    0.5 m steps at 10 Hz (frame counting: 0.25 m steps and twice the steps)."""
    shards, run, motion = timed
    out = tmp_path / "tok"
    res = runner.invoke(app, ["export-tokens", str(run), "--data", str(shards), "--out", str(out), "--patch", "4,4,2",
                              "--past-s", "0.2", "--future-s", "0.3"])
    assert res.exit_code == 0, res.output
    m, gap = _rows(out, "gap")
    row = gap[3]  # t0 = 0.3 s: waypoints at 0.1, 0.2, 0.3, 0.4 (dropped), 0.5, 0.6 s
    x = dict(motion["gap"])
    expected = [x[0.1] - x[0.3], x[0.2] - x[0.3], 0.0, (x[0.3] + x[0.5]) / 2 - x[0.3], x[0.5] - x[0.3], x[0.6] - x[0.3]]
    assert row["traj_valid"] == [True] * 6
    np.testing.assert_allclose(np.asarray(row["traj_xy"]).reshape(-1, 2)[:, 0], expected, atol=1e-12)
    last = gap[-1]  # t0 = 0.8 s: no frame after it, nothing extrapolated
    assert last["traj_valid"] == [True, True, True, False, False, False]

    _, fast = _rows(out, "fast")
    row = fast[6]  # t0 = 0.3 s at x = 1.5 m
    assert row["traj_valid"] == [True] * 6
    np.testing.assert_allclose(np.asarray(row["traj_xy"]).reshape(-1, 2)[:, 0], [-1.0, -0.5, 0, 0.5, 1.0, 1.5],
                               atol=1e-12)
    tj = m["trajectory"]
    assert (tj["dt_ns"], tj["past_steps"], tj["future_steps"], tj["rate_hz"]) == (100_000_000, 2, 3, 10.0)
    assert tj["tolerance_ns"] == {"fast": 125_000_000, "gap": 250_000_000}
    assert tj["rule"] == "waypoint k at timestamp_ns + (k - past_steps) * dt_ns"

    # the same scene at the source rate, on request
    out20 = tmp_path / "tok20"
    res = runner.invoke(app, ["export-tokens", str(run), "--data", str(shards), "--out", str(out20), "--patch", "4,4,2",
                              "--past-s", "0.1", "--future-s", "0.1", "--traj-rate", "20", "--split", "val"])
    assert res.exit_code == 0, res.output
    m, fast = _rows(out20, "fast")
    assert (m["trajectory"]["dt_ns"], m["trajectory"]["past_steps"], m["trajectory"]["future_steps"]) == (50_000_000, 2, 2)
    np.testing.assert_allclose(np.asarray(fast[6]["traj_xy"]).reshape(-1, 2)[:, 0], [-0.5, -0.25, 0, 0.25, 0.5],
                               atol=1e-12)


def test_export_trajectory_options_are_checked_before_any_output(timed, tmp_path):
    shards, run, _ = timed
    base = ["export-tokens", str(run), "--data", str(shards), "--patch", "4,4,2"]
    for extra, msg in ((["--past-s", "0.25"], "--past-s 0.25 is not a whole number of waypoints at --traj-rate 10"),
                       (["--traj-rate", "0"], "--traj-rate must be a positive"),
                       (["--traj-tolerance-ms", "-1"], "--traj-tolerance-ms must be >= 0")):
        res = runner.invoke(app, [*base, "--out", str(tmp_path / "o"), *extra])
        assert res.exit_code == 2 and msg in res.output, res.output
        assert not (tmp_path / "o").exists()
    out = tmp_path / "tight"
    res = runner.invoke(app, [*base, "--out", str(out), "--past-s", "0", "--future-s", "0.2",
                              "--traj-tolerance-ms", "150", "--split", "train"])
    assert res.exit_code == 0, res.output
    m, gap = _rows(out, "gap")
    assert m["trajectory"]["tolerance_ns"] == {"gap": 150_000_000}
    assert gap[3]["traj_valid"] == [True, False, True]  # the 0.2 s gap at 0.4 s is no longer bridged


def test_export_rerun_with_other_trajectory_options_is_refused(timed, tmp_path):
    """A rerun into the same --out reuses finished scenes: with another --traj-rate their rows would have
    other column lengths than the new manifest says. Refused in one line; the same options still resume."""
    shards, run, _ = timed
    out = tmp_path / "tok"
    args = ["export-tokens", str(run), "--data", str(shards), "--out", str(out), "--patch", "4,4,2", "--past-s", "0.2",
            "--future-s", "0.2", "--split", "train"]
    assert runner.invoke(app, args).exit_code == 0
    manifest = (out / "tokens_manifest.json").read_bytes()
    res = runner.invoke(app, [*args, "--traj-rate", "20"])
    assert res.exit_code == 2 and "exported with other trajectory options" in res.output, res.output
    assert (out / "tokens_manifest.json").read_bytes() == manifest
    assert runner.invoke(app, args).exit_code == 0
