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
