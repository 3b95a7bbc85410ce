"""Threat: a shared checkpoint whose pickle runs code when loaded (issue 15.1). Every command that reads a
checkpoint (eval-recon, export-tokens, fit --resume) must refuse it in one line, and nothing of it may run:
the payload would create a file, which must not exist afterwards."""

import shutil

import pytest
import torch
from typer.testing import CliRunner

from tests.engine_fixtures import tiny_run_on_three_scenes
from tritool.cli.app import app

runner = CliRunner()


class Payload:
    """Unpickling this calls open(marker, "w"): it creates the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture(scope="module")
def run_and_shards(tmp_path_factory):
    return tiny_run_on_three_scenes(tmp_path_factory)


def poison(src, dst, marker):
    """A real, loadable checkpoint with the payload tucked into its config."""
    state = torch.load(src, map_location="cpu", weights_only=True)
    state["config"]["note"] = Payload(marker)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, dst)


def _refused(res, marker):
    assert res.exit_code == 2, res.output
    errors = [line for line in res.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "refused" in errors[0] and "could run code" in errors[0], res.output
    assert "Traceback" not in res.output
    assert not marker.exists(), "the checkpoint's payload ran"


def test_payload_runs_under_plain_unpickling(run_and_shards, tmp_path):
    """The payload is live: loading it the unsafe way does create the file (so the tests below can fail)."""
    run, _ = run_and_shards
    marker = tmp_path / "pwned"
    poison(run / "model.pt", tmp_path / "evil.pt", marker)
    torch.load(tmp_path / "evil.pt", map_location="cpu", weights_only=False)
    assert marker.exists()


def test_eval_recon_refuses(run_and_shards, tmp_path):
    run, shards = run_and_shards
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil_run"
    shutil.copytree(run, evil)
    poison(run / "model.pt", evil / "model.pt", marker)
    res = runner.invoke(app, ["eval-recon", str(evil), "--data", str(shards), "--out", str(tmp_path / "e")])
    _refused(res, marker)
    assert "model.pt" in res.output and not (tmp_path / "e").exists()


def test_export_tokens_refuses(run_and_shards, tmp_path):
    run, shards = run_and_shards
    marker = tmp_path / "pwned"
    poison(run / "model.pt", tmp_path / "evil.pt", marker)
    res = runner.invoke(app, ["export-tokens", str(tmp_path / "evil.pt"), "--data", str(shards),
                              "--out", str(tmp_path / "tok"), "--patch", "4,4,2"])
    _refused(res, marker)
    assert not (tmp_path / "tok").exists()


def test_fit_resume_refuses(run_and_shards, tmp_path):
    run, shards = run_and_shards
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil_run"
    shutil.copytree(run, evil)
    (evil / "model.pt").unlink()
    newest = sorted((evil / "checkpoints").glob("step-*.pt"))[-1]
    poison(newest, newest, marker)
    before = sorted((p.name, p.stat().st_size) for p in evil.rglob("*"))
    res = runner.invoke(app, ["fit", "--data", str(shards), "--out", str(evil), "--resume"])
    _refused(res, marker)
    assert newest.name in res.output
    assert sorted((p.name, p.stat().st_size) for p in evil.rglob("*")) == before
