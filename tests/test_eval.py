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
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.engine.baselines import equal_budget_baseline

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
    # 2 cam sets x 2 resolutions x 4 methods
    assert len(m["summary"]) == 16 and {e["method"] for e in m["summary"]} == {"triplane", "mean_colour", "equal_budget",
                                                                              "previous_frame"}
    rows = list(csv.DictReader((tmp_path / "e" / "per_image.csv").open()))
    # 3 methods on both frames of c, the previous frame on frame 1 only (scenes a, b, c share their timestamps,
    # so frame 0 of c has none)
    assert len(rows) == len(m["per_image"]) == 2 * (1 + 2) * 2 * 3 + 1 * (1 + 2) * 2
    assert m["previous_frames"] == {"c/0": None, "c/1": ["c", 0]}
    for r, j in zip(rows, m["per_image"]):
        assert float(r["psnr"]) == float(j["psnr"]) and float(r["ssim"]) == j["ssim"]  # "inf": exact (strict JSON)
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


def _log_frames(scene: str, first: int, n: int, t0_ns: int, moved_m: float = 0.0):
    """Frames first..first+n-1 of one log at 10 Hz, renamed into `scene` (a log split into scenes)."""
    from tests.data.fixtures import make_frame
    from tritool.geometry import se3

    out = []
    for i in range(first, first + n):
        f = make_frame(scene, i, t0_ns=t0_ns)
        f.T_world_ego = se3.make_T(np.eye(3), [i * 1.0 + moved_m, 0, 0])
        f.frame_index = i - first
        out.append(f)
    return out


class _ListSource(FakeSource):
    def __init__(self, by_scene):
        super().__init__(scenes=tuple(by_scene), n=0)
        self.by_scene = by_scene

    def frames(self, unit):
        yield from self.by_scene[unit.id]


def test_previous_frame_refs_follow_the_log_across_a_split(tmp_path):
    from tritool.data.frame_shards import ShardSet
    from tritool.engine.baselines import previous_frame_refs

    t0 = 1_700_000_000_000_000_000
    scenes = {"f01": _log_frames("f01", 0, 2, t0), "f2": _log_frames("f2", 2, 1, t0),
              # 0.1 s after f01 too, but 500 m away: another vehicle's log, not the previous frame
              "far": _log_frames("far", 2, 1, t0, moved_m=500.0),
              # 1 s after f2: more than 2.5 frame intervals, no previous frame
              "late": _log_frames("late", 12, 1, t0)}
    ingest(_ListSource(scenes), tmp_path / "s", IngestOptions(command="t"))
    ds = ShardSet(tmp_path / "s")
    prev = previous_frame_refs(ds, ds.refs(split=None))
    got = {k: (None if v is None else (v.scene, v.frame_index)) for k, v in prev.items()}
    assert got == {("f01", 0): None, ("f01", 1): ("f01", 0), ("f2", 0): ("f01", 1), ("far", 0): None,
                   ("late", 0): None}


def test_previous_frame_baseline_by_hand(tmp_path):
    """Held-out f2 (grey levels of frame 2) against the previous frame f01/1 (frame 1's): PSNR by hand."""
    from tests.engine_fixtures import train_tiny

    t0 = 1_700_000_000_000_000_000
    scenes = {"f01": _log_frames("f01", 0, 2, t0), "f2": _log_frames("f2", 2, 1, t0)}
    ingest(_ListSource(scenes), tmp_path / "s", IngestOptions(val_scenes=["f2"], command="t"))
    run = train_tiny(tmp_path / "s", tmp_path / "run", steps=1)
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(tmp_path / "s"), "--out", str(tmp_path / "e")])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert m["previous_frames"] == {"f2/0": ["f01", 1]}
    rows = [r for r in m["per_image"] if r["method"] == "previous_frame"]
    # make_frame: camera k of frame i is the flat grey (40 i + 60 k) % 255, so frames 2 and 1 differ by 40 levels
    assert {r["camera"] for r in rows} == {"CAM_BACK", "CAM_FRONT"}
    for r in rows:
        assert r["previous"] == ["f01", 1]
        assert r["psnr"] == pytest.approx(10 * math.log10(1 / (40 / 255) ** 2), abs=0.05)
    e = next(e for e in m["summary"] if e["method"] == "previous_frame")
    assert e["images"] == 2 and e["psnr_mean"] == pytest.approx(20 * math.log10(255 / 40), abs=0.05)
    tri = [r["psnr"] for r in m["per_image"] if r["method"] == "triplane"]
    assert e["triplane_same_images"]["psnr_mean"] == pytest.approx(float(np.mean(tri)), abs=1e-12)


def test_exact_reconstruction_is_strict_json(trained, tmp_path):
    # At 11x15 the tiny triplane's 1,024 floats exceed the 2 cameras' 2 x 3 x 11 x 15 = 990: the equal-budget
    # baseline keeps every pixel, so its PSNR is inf, which metrics.json writes as the string "inf" (json's bare
    # Infinity is not JSON; strict parsers reject it)
    shards, run = trained
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--resolution", "11x15",
                              "--out", str(tmp_path / "e")])
    assert res.exit_code == 0, res.output

    def no_constants(name):
        raise AssertionError(f"{name} in metrics.json")

    m = json.loads((tmp_path / "e" / "metrics.json").read_text(), parse_constant=no_constants)
    exact = [r for r in m["per_image"] if r["method"] == "equal_budget"]
    assert len(exact) == 4 and all(r["psnr"] == "inf" and r["ssim"] == 1.0 for r in exact)
    eb = next(e for e in m["summary"] if e["method"] == "equal_budget")
    assert eb["psnr_mean"] == "inf" and set(eb["per_camera"]) == {"CAM_FRONT", "CAM_BACK"}
    assert all(v["psnr_mean"] == "inf" for v in eb["per_camera"].values())
    assert all(isinstance(r["psnr"], float) for r in m["per_image"] if r["method"] == "triplane")
    rows = list(csv.DictReader((tmp_path / "e" / "per_image.csv").open()))
    assert [float(r["psnr"]) for r in rows if r["method"] == "equal_budget"] == [math.inf] * 4
