"""`make demo`'s fit command: a new run under the wall-clock budget, --resume when a checkpoint exists."""

from tritool.demo import DEMO_FIT_BUDGET_MIN, fit_args


def test_new_run_uses_the_time_budget(tmp_path):
    args = fit_args(tmp_path / "shards", tmp_path / "run", None, DEMO_FIT_BUDGET_MIN)
    assert args == ["fit", "--data", str(tmp_path / "shards"), "--out", str(tmp_path / "run"), "--preset", "cpu-small",
                    "--time-budget-min", "10"]
    assert fit_args(tmp_path / "s", tmp_path / "run", 600, 2.5)[-4:] == ["--steps", "600", "--time-budget-min", "2.5"]


def test_checkpoint_resumes_with_the_saved_plan(tmp_path):
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "step-0000250.pt").write_bytes(b"")
    assert fit_args(tmp_path / "s", tmp_path / "run", None, 10) == ["fit", "--data", str(tmp_path / "s"), "--out",
                                                                     str(tmp_path / "run"), "--resume"]


def test_run_killed_before_its_first_checkpoint_starts_again(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "metrics.jsonl").write_text("")
    assert "--resume" not in fit_args(tmp_path / "s", run, None, 10) and not run.exists()
    # anything else in the folder: left alone (fit then refuses it in one line)
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "mine.txt").write_text("keep")
    fit_args(tmp_path / "s", run, None, 10)
    assert (run / "mine.txt").read_text() == "keep" and (run / "config.json").exists()


def test_heldout_verdict_compares_on_the_same_images(tmp_path):
    import json

    from tritool.demo import heldout_verdict

    def row(method, psnr, ssim, images, **extra):
        return {"cam_set": "7", "resolution": "64x96", "method": method, "psnr_mean": psnr, "ssim_mean": ssim,
                "images": images, **extra}

    doc = {"heldout_scenes": ["synth-0002"], "triplane_floats": 65536, "summary": [
        row("triplane", 20.9, 0.58, 56), row("mean_colour", 16.03, 0.34, 56), row("equal_budget", 31.0, 0.93, 56),
        row("previous_frame", 22.02, 0.721, 49, triplane_same_images={"psnr_mean": 20.86, "ssim_mean": 0.576}),
        row("triplane", 1.0, 0.1, 56) | {"cam_set": "4"}]}
    (tmp_path / "m.json").write_text(json.dumps(doc))
    lines = heldout_verdict(tmp_path / "m.json")
    text = "\n".join(lines)
    assert "synth-0002" in text and "49 images" in text
    assert "20.86 dB / 0.576" in text and "22.02 dB / 0.721" in text  # the triplane on the 49 images, not all 56
    assert "does not beat copying the previous frame (-1.16 dB)" in text
    assert "31.00 dB" in text and "65,536" in text and "16.03" in text
    doc["summary"][3]["triplane_same_images"]["psnr_mean"] = 23.5
    (tmp_path / "m.json").write_text(json.dumps(doc))
    assert "beats copying the previous frame (+1.48 dB)" in "\n".join(heldout_verdict(tmp_path / "m.json"))
    assert heldout_verdict(tmp_path / "missing.json") == [f"(no metrics at {tmp_path / 'missing.json'})"]
