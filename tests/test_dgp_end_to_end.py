"""DGP end to end through the CLI (issue 24 item 4): `sample-data --scenario dgp` -> ingest -> fit 2 steps with
the LiDAR depth loss -> eval-recon -> export-tokens; and a 2-step fit on the real shared scene's depth."""

from __future__ import annotations

import json
import math

from typer.testing import CliRunner

from tests.engine_fixtures import TINY
from tritool.cli.app import app

runner = CliRunner()


def _fit(shards, run, *extra):
    return runner.invoke(app, ["fit", "--data", str(shards), "--out", str(run), "--steps", "2",
                               *sum((["--set", o] for o in [*TINY, "train.lambda_depth=1.0", *extra]), [])])


def _depth_losses(run) -> list[float]:
    return [json.loads(line)["depth"] for line in (run / "metrics.jsonl").read_text().splitlines()
            if "depth" in json.loads(line)]


def test_sample_data_dgp_ingest_fit_eval_export(tmp_path):
    src, shards, run = tmp_path / "dgp", tmp_path / "shards", tmp_path / "run"
    r = runner.invoke(app, ["sample-data", "--scenario", "dgp", "--out", str(src), "--frames", "2",
                            "--image-size", "32x48", "--cams", "front"])
    assert r.exit_code == 0 and "wrote 2 DGP scenes (4 samples, 16 images, LiDAR)" in r.output, r.output
    r = runner.invoke(app, ["ingest", str(src), "--out", str(shards), "--val-scenes", "dgp-0001"])
    assert r.exit_code == 0 and "detected layout: dgp" in r.output, r.output
    m = json.loads((shards / "manifest.json").read_text())
    assert m["source"]["format"] == "dgp" and m["totals"]["frames"] == 4 and len(m["rig"]) == 4
    assert m["source"]["units"]["dgp-0000"]["depth"]["pixels"] > 0
    r = _fit(shards, run)
    assert r.exit_code == 0, r.output
    losses = _depth_losses(run)
    assert losses and all(math.isfinite(v) and v > 0 for v in losses), losses
    r = runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--cams", "all", "--resolution", "16x24",
                            "--out", str(tmp_path / "eval")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["scenes"] == ["dgp-0001"]
    r = runner.invoke(app, ["export-tokens", str(run), "--data", str(shards), "--out", str(tmp_path / "tok"),
                            "--patch", "4,4,2"])
    assert r.exit_code == 0, r.output
    tm = json.loads((tmp_path / "tok" / "tokens_manifest.json").read_text())
    assert sum(s["rows"] for s in tm["shards"]) == 4


def test_fit_trains_with_the_real_scenes_lidar_depth(shared_data, tmp_path):
    """The shared DGP scene's LiDAR covers ~0.2% of each 1936x1216 image; at fit's 16x24 every label still
    lands (data/dataset.py resize_depth), so the depth loss of a 2-step fit is non-zero and finite."""
    shards = tmp_path / "shards"
    r = runner.invoke(app, ["ingest", str(shared_data / "dgp-scene-3cam"), "--out", str(shards), "--val-fraction", "0"])
    assert r.exit_code == 0, r.output
    r = _fit(shards, tmp_path / "run")
    assert r.exit_code == 0, r.output
    losses = _depth_losses(tmp_path / "run")
    assert losses and all(math.isfinite(v) and v > 0 for v in losses), losses
