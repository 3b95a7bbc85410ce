"""tritool fit: exact resume, DDP sync, bad input. Tiny model on tiny synthetic shards."""

import json
import os
import subprocess
import sys

import pytest
import torch
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.engine.train import StepBatchSampler, DistInfo, fit, lr_at, load_model

from tests.engine_fixtures import TINY, tiny_fit_config


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    ingest(FakeSource(scenes=("a", "b", "c"), n=3), d, IngestOptions(val_scenes=["c"], command="t"))
    return d


def tiny(steps=10, extra=()):
    return tiny_fit_config(steps, extra)


def _params(run):
    return torch.load(run, map_location="cpu", weights_only=True)["model"]


def test_resume_is_bit_exact(shards, tmp_path):
    fit(shards, tmp_path / "straight", tiny(10))
    cfg5 = tiny(10)
    # 5 steps, "killed" (Ctrl-C is simulated by stopping at 5 through a hook), then --resume for the rest
    def stop_at_5(m):
        if m["step"] == 5:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        fit(shards, tmp_path / "split", cfg5, on_step=stop_at_5)
    assert sorted(p.name for p in (tmp_path / "split" / "checkpoints").iterdir()) == ["step-0000005.pt"]
    assert not (tmp_path / "split" / "model.pt").exists()
    # the run recorded its intra-op thread count (1: OMP_NUM_THREADS, tests/conftest.py); the resume sets it
    # again although this process now has 2 and the config passed in asks for 2 (results depend on the count)
    threads_seen = []
    torch.set_num_threads(2)
    try:
        fit(shards, tmp_path / "split", tiny(10, ["train.threads=2"]), resume=True,
            on_step=lambda m: threads_seen.append(torch.get_num_threads()))
        assert threads_seen == [1] * 5 and torch.get_num_threads() == 2  # and gives the process its count back
    finally:
        torch.set_num_threads(1)
    saved = json.loads((tmp_path / "split" / "config.json").read_text())
    assert {k: saved["thread_choice"][k] for k in ("threads", "chosen_by")} == {"threads": 1, "chosen_by": "OMP_NUM_THREADS"}
    a, b = _params(tmp_path / "straight" / "model.pt"), _params(tmp_path / "split" / "model.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    log = [json.loads(l) for l in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in log] == list(range(1, 11))
    straight = [json.loads(l) for l in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    assert [m["loss"] for m in straight] == [m["loss"] for m in log]


def test_run_dir_contents_and_reload(shards, tmp_path):
    fit(shards, tmp_path / "r", tiny(6, ["train.keep_checkpoints=1"]))
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())
    assert cfg["model"]["feat_dim"] == 8 and cfg["train_scenes"] == ["a", "b"] and cfg["cameras"] == ["CAM_FRONT", "CAM_BACK"]
    assert [p.name for p in (tmp_path / "r" / "checkpoints").iterdir()] == ["step-0000006.pt"]
    model, fcfg, path = load_model(tmp_path / "r")
    assert path.name == "model.pt" and fcfg.model.grid.sx == 8
    m = json.loads((tmp_path / "r" / "metrics.jsonl").read_text().splitlines()[-1])
    assert {"loss", "l1", "lpips", "train_psnr", "rays_per_s", "step_time_s", "data_wait_s", "lr"} <= m.keys()


def test_sampler_and_schedule():
    s0 = StepBatchSampler(5, 2, 0, 0, 6, DistInfo(0, 2))
    s1 = StepBatchSampler(5, 2, 0, 0, 6, DistInfo(1, 2))
    steps0, steps1 = list(s0), list(s1)
    # each epoch (5 frames) is covered exactly once across ranks and steps
    flat = [i for a, b in zip(steps0, steps1) for i in a + b][:10]
    assert sorted(flat[:5]) == list(range(5)) and sorted(flat[5:10]) == list(range(5))
    assert list(StepBatchSampler(5, 2, 0, 3, 6, DistInfo(0, 2))) == steps0[3:]  # resume mid-run
    cfg = tiny(100).train
    assert lr_at(0, cfg) == pytest.approx(cfg.lr / 2) and lr_at(cfg.steps, cfg) == pytest.approx(cfg.lr * cfg.min_lr_ratio)


def test_bad_inputs_clear_errors_and_run_dir_intact(shards, tmp_path):
    r = CliRunner()
    args = ["fit", "--data", str(shards), "--out", str(tmp_path / "r"), "--steps", "2"] + sum((["--set", o] for o in TINY), [])
    res = r.invoke(app, args + ["--cams", "9"])
    assert res.exit_code == 2 and "only 2 cameras" in res.output
    res = r.invoke(app, args + ["--cams", "0"])
    assert res.exit_code == 2 and "at least one camera" in res.output
    res = r.invoke(app, args)
    assert res.exit_code == 0, res.output
    ck = tmp_path / "r" / "checkpoints" / "step-0000002.pt"
    ck.write_bytes(ck.read_bytes()[:100])  # corrupt
    before = sorted(p.name for p in (tmp_path / "r").rglob("*"))
    res = r.invoke(app, ["fit", "--data", str(shards), "--out", str(tmp_path / "r"), "--resume"])
    assert res.exit_code == 2 and "cannot read checkpoint" in res.output and "step-0000002.pt" in res.output
    assert sorted(p.name for p in (tmp_path / "r").rglob("*")) == before
    # shards without calibrations (an empty rig in the manifest)
    bad = tmp_path / "nocal"
    bad.mkdir()
    m = json.loads((shards / "manifest.json").read_text())
    m["rig"] = []
    (bad / "manifest.json").write_text(json.dumps(m))
    res = r.invoke(app, ["fit", "--data", str(bad), "--out", str(tmp_path / "r2")])
    assert res.exit_code == 2 and "no camera calibrations" in res.output
    assert not (tmp_path / "r2").exists()


def test_ddp_two_cpu_processes_stay_in_sync(shards, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29533",
           "-m", "tritool", "fit", "--data", str(shards), "--out", str(run), "--steps", "3"]
    cmd += sum((["--set", o] for o in TINY), [])
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    sync = json.loads((run / "ddp_sync.json").read_text())
    assert sync["world"] == 2 and sync["param_checksums"][0] == sync["param_checksums"][1]
    assert (run / "model.pt").exists()


def _cli_fit(shards, out, *extra):
    return CliRunner().invoke(app, ["fit", "--data", str(shards), "--out", str(out),
                                    *sum((["--set", o] for o in TINY), []), *extra])


def test_resume_shows_the_saved_runs_totals(shards, tmp_path):
    def stop_at_4(m):
        if m["step"] == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt) as e:
        fit(shards, tmp_path / "r", tiny(10), on_step=stop_at_4)
    assert str(e.value) == ("interrupted at step 4 of 10: checkpoint saved "
                            f"({tmp_path / 'r' / 'checkpoints' / 'step-0000004.pt'}); rerun with --resume to continue")
    events = []
    fit(shards, tmp_path / "r2", tiny(3), on_event=lambda k, i: events.append((k, i)))
    assert events == [("start", {"start": 0, "steps": 3, "resumed": False, "threads": 1,
                                 "threads_chosen": "1 intra-op thread (OMP_NUM_THREADS)"})]  # tests/conftest.py
    # the CLI's preset says 2400 steps; the saved run has 10, 4 of them done
    res = _cli_fit(shards, tmp_path / "r", "--resume")
    assert res.exit_code == 0, res.output
    assert "10/10" in res.output and "2400" not in res.output and "done: step 10 of 10" in res.output


def test_interrupt_before_the_first_step_says_nothing_was_saved(shards, tmp_path, monkeypatch):
    from tritool.data.dataset import FrameDataset

    def ctrl_c(self, i):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(FrameDataset, "__getitem__", ctrl_c)  # Ctrl-C while the first batch loads
        res = _cli_fit(shards, tmp_path / "r", "--steps", "10")
    assert res.exit_code == 130
    assert "interrupted before the first step: nothing was saved" in res.output, res.output
    assert not (tmp_path / "r").exists()  # so the same command starts again, not refused as an existing run
    with monkeypatch.context() as m:
        m.setattr("tritool.engine.train.build_model", lambda cfg: (_ for _ in ()).throw(KeyboardInterrupt()))
        res = _cli_fit(shards, tmp_path / "r", "--steps", "10")  # Ctrl-C during set-up
    assert res.exit_code == 130 and "nothing was saved" in res.output and not (tmp_path / "r").exists()

    # a finished run (model.pt lost after its last checkpoint) resumes to nothing: no step, model.pt back
    assert _cli_fit(shards, tmp_path / "r", "--steps", "3").exit_code == 0
    (tmp_path / "r" / "model.pt").unlink()
    before = sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir())
    with monkeypatch.context() as m:
        m.setattr(FrameDataset, "__getitem__", ctrl_c)  # would interrupt if any frame were loaded
        res = _cli_fit(shards, tmp_path / "r", "--resume")
    assert res.exit_code == 0 and "nothing to train: the run in" in res.output and "already finished" in res.output
    assert (tmp_path / "r" / "model.pt").exists()
    assert sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir()) == before


def test_interrupt_before_the_first_resumed_step(shards, tmp_path, monkeypatch):
    from tritool.data.dataset import FrameDataset

    def stop_at_2(m):
        if m["step"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(shards, tmp_path / "r", tiny(6), on_step=stop_at_2)
    snapshot = lambda: sorted((p.name, p.read_bytes()) for p in (tmp_path / "r").rglob("*") if p.is_file())  # noqa: E731
    before = snapshot()
    monkeypatch.setattr(FrameDataset, "__getitem__", lambda self, i: (_ for _ in ()).throw(KeyboardInterrupt()))
    res = _cli_fit(shards, tmp_path / "r", "--resume")
    assert res.exit_code == 130
    assert ("interrupted before step 3 of 6: nothing new saved (the checkpoint at step 2 is kept); "
            "rerun with --resume to continue") in " ".join(res.output.split()), res.output
    assert snapshot() == before


def test_steps_below_one_are_refused_before_anything_is_written(shards, tmp_path):
    """Issue 22.6: `fit --steps -5` (or 0) said "already finished" with exit 0 and wrote an untrained model.pt."""
    for bad in ("-5", "0"):
        res = _cli_fit(shards, tmp_path / "r", "--steps", bad)
        assert res.exit_code == 2 and res.output.strip() == f"error: --steps must be at least 1, got {bad}", res.output
    res = _cli_fit(shards, tmp_path / "r", "--set", "train.steps=0")
    assert res.exit_code == 2
    assert res.output.strip() == "error: train.steps must be a whole number of steps, at least 1; got 0"
    res = _cli_fit(shards, tmp_path / "r", "--threads", "0")
    assert res.exit_code == 2 and res.output.strip() == "error: --threads must be a whole number from 1 to 1024, got 0"
    assert not (tmp_path / "r").exists()


def test_resume_from_an_older_checkpoint_logs_each_step_once(shards, tmp_path):
    """Issue 22.15: a process killed after step 8 whose newest checkpoint is step 5 (SIGKILL: no checkpoint at
    the kill) had logged steps 6-8, and the resume logged them again. The resumed log holds each step once."""
    fit(shards, tmp_path / "straight", tiny(10))

    def stop_at_8(m):
        if m["step"] == 8:
            raise KeyboardInterrupt

    run = tmp_path / "r"
    with pytest.raises(KeyboardInterrupt):
        fit(shards, run, tiny(10), on_step=stop_at_8)
    (run / "checkpoints" / "step-0000008.pt").unlink()  # the newest left is step 5
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 9, "loss": 0.1')  # and a line torn by the kill
    fit(shards, run, tiny(10), resume=True)
    text = (run / "metrics.jsonl").read_text()
    log = [json.loads(line) for line in text.splitlines()]
    assert [m["step"] for m in log] == list(range(1, 11)) and text.endswith("\n")
    straight = [json.loads(line) for line in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    assert [m["loss"] for m in log] == [m["loss"] for m in straight]
    assert not [p.name for p in run.iterdir() if p.name.startswith(".tritool-tmp-")]
