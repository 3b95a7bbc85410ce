"""eval-recon: metrics.json == table == CSV, held-out only, baselines, report files, bad input."""

import csv
import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tests.engine_fixtures import tiny_run_on_three_scenes
from tritool.cli.app import app
from tritool.data.ingest import IngestOptions, ingest
from tritool.engine.evaluate import equal_budget_baseline

runner = CliRunner()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run, shards = tiny_run_on_three_scenes(tmp_path_factory)
    return shards, run


def test_eval_outputs_agree_and_use_held_out_only(trained, tmp_path):
    shards, run = trained
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--cams", "1", "--cams", "all",
                              "--resolution", "16x24,12x20", "--out", str(tmp_path / "e"), "--report", str(tmp_path / "rep")])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert m["split"] == "heldout" and m["scenes"] == ["c"] and m["frames"] == 2 and m["train_scenes"] == ["a", "b"]
    assert {r["scene"] for r in m["per_image"]} == {"c"}
    assert "gaussian_weights=True" in m["metric_settings"]["ssim"]
    # 2 cam sets x 2 resolutions x 3 methods
    assert len(m["summary"]) == 12 and {e["method"] for e in m["summary"]} == {"triplane", "mean_colour", "equal_budget"}
    rows = list(csv.DictReader((tmp_path / "e" / "per_image.csv").open()))
    assert len(rows) == len(m["per_image"]) == 2 * (1 + 2) * 2 * 3
    for r, j in zip(rows, m["per_image"]):
        assert float(r["psnr"]) == j["psnr"] and float(r["ssim"]) == j["ssim"]
    # summary means are the means of the per-image rows, and the table prints them
    e = next(e for e in m["summary"] if e["cam_set"] == "all" and e["resolution"] == "12x20" and e["method"] == "triplane")
    sel = [j["psnr"] for j in m["per_image"] if j["cam_set"] == "all" and j["resolution"] == "12x20" and j["method"] == "triplane"]
    assert e["psnr_mean"] == pytest.approx(float(np.mean(sel)), rel=0, abs=1e-12)
    assert f"{e['psnr_mean']:.2f} ± {e['psnr_std']:.2f}" in res.output
    assert "split 'heldout'" in res.output
    assert (tmp_path / "rep" / "index.html").exists() and len(list((tmp_path / "rep").glob("*_grid.png"))) == 8
    assert len(list((tmp_path / "rep").glob("*_planes_pca.png"))) == 8


def test_mean_colour_baseline_comes_from_training_split(trained, tmp_path):
    shards, run = trained
    runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--cams", "1", "--out", str(tmp_path)])
    m = json.loads((tmp_path / "metrics.json").read_text())
    # FakeSource: CAM_FRONT of frame i is grey 40*i + 60 -> training frames a0, a1, b0, b1 average (60+100)/2
    np.testing.assert_allclose(m["train_mean_colours"]["CAM_FRONT"], [80 / 255] * 3, atol=2 / 255)
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--cams", "1", "--split", "train",
                              "--out", str(tmp_path / "t")])
    assert res.exit_code == 0 and "split 'train'" in res.output


def test_equal_budget_baseline_keeps_the_budget():
    gt = np.random.default_rng(0).uniform(size=(64, 96, 3))
    rec, (h, w) = equal_budget_baseline(gt, n_cameras=4, floats=4 * 3 * 24 * 36)
    assert (h, w) == (24, 36) and rec.shape == gt.shape
    flat = np.full((64, 96, 3), 0.25)
    assert np.allclose(equal_budget_baseline(flat, 7, 10_000)[0], 0.25, atol=1e-6)


@pytest.mark.parametrize("args,msg", [
    (["--resolution", "0x10"], "must be positive"),
    (["--resolution", "abc"], "must look like HxW"),
    (["--resolution", "8x12"], "needs at least 11 pixels"),
    (["--cams", "5"], "only 2 cameras"),
    (["--cams", "CAM_FRONT_WIDE"], "unknown camera"),
    (["--split", "nope"], "--split must be"),
    (["--split", "all"], "--split must be"),
])
def test_bad_inputs(trained, tmp_path, args, msg):
    shards, run = trained
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--out", str(tmp_path), *args])
    assert res.exit_code == 2 and msg in res.output, res.output
    assert not (tmp_path / "metrics.json").exists()


def test_empty_split(trained, tmp_path):
    shards, run = trained
    only_train = tmp_path / "s"
    ingest(FakeSource(scenes=("a",), n=1), only_train, IngestOptions(command="t"))
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(only_train), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "split 'heldout' is empty" in res.output, res.output


def test_identical_images_psnr_inf_is_reported():
    from tritool.metrics.image import mean_std, psnr

    img = np.zeros((4, 4, 3))
    assert math.isinf(psnr(img, img)) and math.isinf(mean_std([psnr(img, img), 20.0])[0])


def test_masks_exclude_pixels_per_camera(trained, tmp_path):
    import cv2

    shards, run = trained
    base = ["eval-recon", str(run), "--data", str(shards), "--cams", "all"]
    assert runner.invoke(app, base + ["--out", str(tmp_path / "nomask")]).exit_code == 0
    masks = tmp_path / "masks"
    masks.mkdir()
    hood = np.zeros((16, 24), np.uint8)
    hood[10:] = 255  # bottom rows of CAM_FRONT are the "hood": excluded
    cv2.imwrite(str(masks / "CAM_FRONT.png"), hood)
    res = runner.invoke(app, base + ["--masks", str(masks), "--out", str(tmp_path / "mask")])
    assert res.exit_code == 0, res.output
    a = json.loads((tmp_path / "nomask" / "metrics.json").read_text())["per_image"]
    b = json.loads((tmp_path / "mask" / "metrics.json").read_text())["per_image"]
    for ra, rb in zip(a, b):
        if ra["camera"] == "CAM_BACK":
            assert ra["psnr"] == rb["psnr"] and ra["ssim"] == rb["ssim"]
        elif ra["method"] == "triplane":
            assert ra["psnr"] != rb["psnr"]
