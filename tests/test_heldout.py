"""Held-out means held out (SPEC §1): the reviewer's case. Scenes a, b, c; the manifest holds out c; `fit
--val-scenes a` must train on b alone, record that in config.json and in every checkpoint, and eval-recon
must score exactly a and c, refuse b unless asked for --split train, and take the mean-colour baseline from
b even when given a bare checkpoint file."""

import json
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource, make_frame
from tests.engine_fixtures import TINY
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest

runner = CliRunner()
# FakeSource's CAM_FRONT of frame i is grey 40*i + 60; with these frame counts each scene's mean differs:
# a: 60, b: (60+100+140)/3 = 100, c: 80. The manifest's train split (a, b) would average 90.
FRAMES = {"a": 1, "b": 3, "c": 2}


class UnevenSource(FakeSource):
    def frames(self, unit):
        for i in range(FRAMES[unit.id]):
            yield make_frame(unit.id, i)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    root = tmp_path_factory.mktemp("heldout")
    shards = root / "shards"
    ingest(UnevenSource(scenes=("a", "b", "c")), shards, IngestOptions(val_scenes=["c"], command="t"))
    run = root / "run"
    res = runner.invoke(app, ["fit", "--data", str(shards), "--out", str(run), "--steps", "5", "--val-scenes", "a",
                              *sum((["--set", o] for o in TINY), [])])
    assert res.exit_code == 0, res.output
    return shards, run


def test_fit_trains_on_neither_manifest_val_nor_val_scenes(case):
    shards, run = case
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train_scenes"] == ["b"] and cfg["heldout_scenes"] == ["a", "c"]
    # every checkpoint knows it by itself
    for ck in [run / "model.pt", *sorted((run / "checkpoints").glob("*.pt"))]:
        c = torch.load(ck, map_location="cpu", weights_only=True)["config"]
        assert c["train_scenes"] == ["b"] and c["heldout_scenes"] == ["a", "c"], ck


def test_eval_scores_exactly_the_heldout_scenes(case, tmp_path):
    shards, run = case
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--cams", "1", "--out", str(tmp_path / "e")])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert m["split"] == "heldout" and m["scenes"] == ["a", "c"] and m["frames"] == 3
    assert m["train_scenes"] == ["b"] and m["heldout_scenes"] == ["a", "c"] and m["mean_colour_scenes"] == ["b"]
    assert {r["scene"] for r in m["per_image"]} == {"a", "c"}
    assert "split 'heldout'" in res.output and "trained on b" in res.output
    # "val" still means the run's held-out scenes
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--cams", "1", "--split", "val",
                              "--out", str(tmp_path / "v")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "v" / "metrics.json").read_text())["scenes"] == ["a", "c"]


def test_trained_scene_is_refused_unless_split_train(case, tmp_path):
    shards, run = case
    base = ["eval-recon", str(run), "--data", str(shards), "--cams", "1"]
    res = runner.invoke(app, base + ["--scenes", "b,c", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "['b'] were trained on by this run" in res.output and "--split train" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "r").exists()
    res = runner.invoke(app, base + ["--split", "train", "--out", str(tmp_path / "t")])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "t" / "metrics.json").read_text())
    assert m["split"] == "train" and m["scenes"] == ["b"]
    assert " ".join(res.output.split()).count("split 'train'") == 3  # summary table, per-camera table, closing line
    res = runner.invoke(app, base + ["--scenes", "c", "--out", str(tmp_path / "c")])
    assert res.exit_code == 0 and json.loads((tmp_path / "c" / "metrics.json").read_text())["scenes"] == ["c"]


def test_checkpoint_file_alone_knows_its_scenes_and_baseline(case, tmp_path):
    shards, run = case
    lone = tmp_path / "elsewhere" / "model.pt"  # no config.json beside it
    lone.parent.mkdir()
    shutil.copy(run / "model.pt", lone)
    res = runner.invoke(app, ["eval-recon", str(lone), "--data", str(shards), "--cams", "1", "--out", str(tmp_path / "e")])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert m["scenes"] == ["a", "c"] and m["train_scenes"] == ["b"]
    # mean colour of CAM_FRONT over b's frames (100/255), not over the manifest's train split (90/255)
    np.testing.assert_allclose(m["train_mean_colours"]["CAM_FRONT"], [100 / 255] * 3, atol=2 / 255)
    assert m["trained_on_cameras"] == ["CAM_FRONT", "CAM_BACK"]


def test_val_scenes_cannot_empty_the_training_set(case, tmp_path):
    shards, _ = case
    res = runner.invoke(app, ["fit", "--data", str(shards), "--out", str(tmp_path / "r"), "--val-scenes", "a,b",
                              *sum((["--set", o] for o in TINY), [])])
    assert res.exit_code == 2 and "no scene left to train on" in res.output
    assert not (tmp_path / "r").exists()
