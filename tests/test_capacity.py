"""bench capacity: the ladder's outputs agree with each other, floors sit on the same images, the
autoencoder is reused by a rerun."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tests.engine_fixtures import TINY
from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest

runner = CliRunner()


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    ingest(FakeSource(scenes=("a", "b", "c"), n=2), out, IngestOptions(val_scenes=["c"], command="t"))
    return out


def _strict(text):
    def no_constants(name):
        raise AssertionError(f"{name} in capacity.json")

    return json.loads(text, parse_constant=no_constants)


def _args(shards, work):
    sets = [x for s in TINY if not s.startswith("train.num_workers") for x in ("--set", s)]
    return ["bench", "capacity", "--data", str(shards), "--work", str(work), "--frames", "2", "--ad-steps", "6",
            "--ad-eval-every", "3", "--ae-steps", "3", "--resolution", "16x24,24x36", "--threads", "1", *sets]


def test_capacity_ladder_outputs(shards, tmp_path):
    res = runner.invoke(app, _args(shards, tmp_path / "w"))
    assert res.exit_code == 0, res.output
    m = _strict((tmp_path / "w" / "capacity.json").read_text())
    assert m["train_frames"] == [["a", 0], ["a", 1]] and m["heldout_frames"] == [["c", 0], ["c", 1]]
    assert m["train_scenes"] == ["a", "b"] and m["heldout_scenes"] == ["c"]
    assert [p["step"] for p in m["stages"]["a"]["curve"]] == [0, 3, 6] and m["stages"]["a"]["steps"] == 6
    assert m["stages"]["b"]["steps"] == 3 and m["stages"]["b"]["cost"]["cpu_s_per_step"] > 0
    assert m["triplane_floats"] == 8 * (8 * 8 + 8 * 4 + 8 * 4) and m["image_floats_per_frame"]["16x24"] == 2 * 3 * 16 * 24
    methods = {(e["frames"], e["method"]) for e in m["summary"]}
    assert methods == {("train", x) for x in ("a", "b", "mean_colour", "previous_frame", "equal_budget")} | \
        {("heldout", x) for x in ("c", "mean_colour", "previous_frame", "equal_budget")}
    for e in m["summary"]:
        sel = [float(r["psnr"]) for r in m["per_image"]  # "inf": an exact reconstruction (flat FakeSource images)
               if (r["frames"], r["resolution"], r["method"]) == (e["frames"], e["resolution"], e["method"])]
        assert float(e["psnr_mean"]) == pytest.approx(float(np.mean(sel)), abs=1e-12) and e["images"] == len(sel)
    by = {(e["frames"], e["resolution"], e["method"]): e for e in m["summary"]}
    for r in ("16x24", "24x36"):
        lo = m["losses"][r]
        assert lo["amortisation_db"] == pytest.approx(by["train", r, "a"]["psnr_mean"] - by["train", r, "b"]["psnr_mean"])
        assert lo["generalisation_db"] == pytest.approx(by["train", r, "b"]["psnr_mean"] - by["heldout", r, "c"]["psnr_mean"])
        # scenes a, b, c share their timestamps: only the second frame of each has a previous frame (2 cameras)
        assert by["train", r, "previous_frame"]["images"] == 2 and by["heldout", r, "previous_frame"]["images"] == 2
    assert m["previous_frames"] == {"a/0": None, "a/1": ["a", 0], "c/0": None, "c/1": ["c", 0]}
    md = (tmp_path / "w" / "capacity.md").read_text()
    assert "(a) ceiling: auto-decoding" in md and "amortisation loss (a - b)" in md
    a = by["train", "16x24", "a"]
    assert f"{a['psnr_mean']:.2f} / {a['ssim_mean']:.3f}" in md
    for f in ("strip_a.png", "strip_b.png", "strip_c.png", "curve.png"):
        assert (tmp_path / "w" / f).stat().st_size > 0
    assert m["footprint"]["source"].startswith("rendered depth of stage (a)")  # FakeSource frames have no depth

    assert m["equal_budget_exact"] == []

    # a rerun reuses the autoencoder (same config and scenes): the training cost recorded the first time.
    # At 11x15 the 1,024 floats exceed the images' 2 x 3 x 11 x 15 = 990: the equal budget is exact, not scored
    # (no Infinity in the JSON), and the table says so.
    again = runner.invoke(app, _args(shards, tmp_path / "w") + ["--stages", "b,c", "--resolution", "16x24,11x15"])
    assert again.exit_code == 0 and "reusing the autoencoder" in again.output, again.output

    m2 = _strict((tmp_path / "w" / "capacity.json").read_text())
    assert m2["equal_budget_exact"] == ["11x15"] and m2["resolutions"] == ["16x24", "11x15"]
    assert {e["method"] for e in m2["summary"] if e["resolution"] == "11x15"} == {"b", "c", "mean_colour",
                                                                                 "previous_frame"}
    assert "| bicubic at equal budget | train (2) | " in (tmp_path / "w" / "capacity.md").read_text()
    assert "exact: the triplane has as many floats as the images" in (tmp_path / "w" / "capacity.md").read_text()
    assert m2["stages"]["b"]["cost"] == m["stages"]["b"]["cost"] and "a" not in m2["stages"]
    assert by["train", "16x24", "b"]["psnr_mean"] == next(
        e["psnr_mean"] for e in m2["summary"] if (e["frames"], e["resolution"], e["method"]) == ("train", "16x24", "b"))


@pytest.mark.parametrize("args,msg", [
    (["--stages", "a,x"], "unknown stage"),
    (["--frames", "0"], "--frames must be >= 1"),
    (["--patch", "8,8"], "--patch takes three integers"),
    (["--scenes", "zz"], "unknown scene"),
    (["--scenes", "c"], "none of them is a training scene"),
    (["--resolution", "16x24,8x12"], "--resolution 8x12: SSIM's Gaussian window (sigma 1.5) needs at least 11 pixels"),
])
def test_capacity_bad_options(shards, tmp_path, args, msg):
    res = runner.invoke(app, _args(shards, tmp_path / "w") + args)
    assert res.exit_code == 2 and msg in res.output, res.output
    assert not (tmp_path / "w" / "capacity.json").exists() and not list((tmp_path / "w").glob("ae-*"))
