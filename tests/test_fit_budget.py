"""fit's wall-clock budget (issue 16.6, re-planning: issue 22) and its data-wait log: a fake clock makes step
times exact, so the plans, the stop and the resume are checked step for step."""

import json

import pytest
import torch

from tests.data.fixtures import FakeSource
from tests.engine_fixtures import tiny_fit_config
from tritool.data.dataset import FrameDataset
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.engine import time_budget as budget_mod
from tritool.engine.time_budget import Plan, TimeBudget
from tritool.engine.train import budget_plan_step, fit, lr_at, planned_steps


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    ingest(FakeSource(scenes=("a", "b", "c"), n=3), d, IngestOptions(val_scenes=["c"], command="t"))
    return d


class FakeClock:
    """Time moves only when a test says so: `tick(step)` seconds after each step."""

    def __init__(self, tick=lambda step: 1.0):
        self.t, self.tick = 0.0, tick

    def __call__(self):
        return self.t

    def on_step(self, m):
        self.t += self.tick(m["step"])


def _params(path):
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def _log(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_planned_steps_by_hand():
    # demo numbers: 50 warm-up steps took 11 s at 0.22 s/step, 600 s budget -> (600-11)*0.95/0.22 = 2543 more: capped
    assert planned_steps(50, 11.0, 600.0, 0.22, 2400) == 2400
    # a 3x slower machine: (600-30)*0.95/0.6 = 902.5 -> 50 + 902
    assert planned_steps(50, 30.0, 600.0, 0.6, 2400) == 952
    # budget already spent: no more steps, never fewer than done
    assert planned_steps(50, 700.0, 600.0, 0.6, 2400) == 50
    cfg = tiny_fit_config(40).train
    assert cfg.warmup_steps == 2 and budget_plan_step(cfg) == 5  # at least 5 timed steps


def test_budget_fixes_the_step_count_and_equals_a_plain_run(shards, tmp_path):
    clock = FakeClock()  # 1 s per step
    # the plan comes at the end of the warm-up (5 steps), whose lr does not depend on the total
    cfg = tiny_fit_config(40, ["train.time_budget_s=20", "train.warmup_steps=5"])
    last = fit(shards, tmp_path / "budget", cfg, on_step=clock.on_step, clock=clock)
    # step k ends at k-1 s; at step 5: 4 s for 4 steps after the first -> 1 s/step; 5 + floor((20-4)*0.95) = 20
    assert last["step"] == 20 and last["steps_total"] == 20 and "stopped_by" not in last
    saved = json.loads((tmp_path / "budget" / "config.json").read_text())
    assert saved["train"]["steps"] == 20 and saved["train"]["time_budget_s"] == 20
    # a steady machine: one plan, no re-plan
    assert saved["time_budget"] == {"budget_s": 20.0, "requested_steps": 40,
                                    "plans": [{"at_step": 5, "steps": 20, "sec_per_step": 1.0}]}
    log = _log(tmp_path / "budget")
    assert [m["step"] for m in log] == list(range(1, 21))
    assert [m["steps_total"] for m in log] == [40] * 4 + [20] * 16 and log[4]["planned_steps"] == 20
    # the cosine ends at its floor on the planned step count
    plain_cfg = tiny_fit_config(20, ["train.warmup_steps=5"])
    assert log[-1]["lr"] == pytest.approx(lr_at(19, plain_cfg.train))
    # ... and the whole run is exactly `--steps 20`
    fit(shards, tmp_path / "plain", plain_cfg)
    a, b = _params(tmp_path / "budget" / "model.pt"), _params(tmp_path / "plain" / "model.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [m["loss"] for m in log] == [m["loss"] for m in _log(tmp_path / "plain")]


def _plans(run):
    return [(p["at_step"], p["steps"], p["sec_per_step"])
            for p in json.loads((run / "config.json").read_text())["time_budget"]["plans"]]


def test_budget_replans_a_run_that_slows_down_and_finishes_its_schedule(shards, tmp_path):
    """Issue 22: a plan fixed at the warm-up speed was stopped by the budget mid-cosine when the machine slowed.
    Now the remaining steps are re-planned from the recent speed and the cosine follows to its floor."""
    clock = FakeClock(lambda step: 1.0 if step <= 5 else 3.0)  # planned at 1 s/step, then 3 s/step
    last = fit(shards, tmp_path / "r", tiny_fit_config(40, ["train.time_budget_s=20"]), on_step=clock.on_step,
               clock=clock)
    # step k ends at e(k) = min(k-1, 5) + 3 * max(0, k-6) s; the speed is the mean of the step durations from
    # step 3 on (steps 1-2: start-up). At 7: 7/5 = 1.4 s/step, 8 + 13 * 1.4 > 20 -> 7 + floor(12 * .95 / 1.4) = 15;
    # at 8: 10/6, 11 + 7 * 10/6 > 20 -> 8 + floor(9 * .95 * .6) = 13; at 9: 13/7 -> 9 + floor(6 * .95 * 7/13) = 12;
    # at 10: 2.0 -> 10 + floor(3 * .95 / 2) = 11; at 11 (e = 20 s) the plan is done.
    assert _plans(tmp_path / "r") == [(5, 20, 1.0), (7, 15, 1.4), (8, 13, pytest.approx(10 / 6)),
                                      (9, 12, pytest.approx(13 / 7)), (10, 11, 2.0)]
    assert last["step"] == last["steps_total"] == 11 and "stopped_by" not in last
    assert last["train_elapsed_s"] == 20.0  # inside the budget
    final = torch.load(tmp_path / "r" / "model.pt", map_location="cpu", weights_only=True)
    assert final["step"] == 11 and "stopped_by" not in final["config"]
    # the schedule is the recorded plans' (lr continuous at each re-plan, at its end at the last plan's total)
    budget = TimeBudget.from_record(final["config"]["time_budget"], 5, 11)
    tc = tiny_fit_config(40).train
    log = _log(tmp_path / "r")
    assert [m["lr"] for m in log] == [lr_at(i, tc, budget) for i in range(11)]
    assert budget.progress(11, tc.warmup_steps) == 1.0 and [m["steps_total"] for m in log][5:] == [20, 15, 13, 12, 11, 11]


def test_progress_follows_each_plan_to_its_floor():
    b = TimeBudget(20, 40, 5, plans=[Plan(5, 20, 1.0)])
    p5 = 3 / 38  # warm-up 2: the requested 40 steps' cosine until the first plan
    assert b.progress(4, 2) == pytest.approx(2 / 38) and b.progress(5, 2) == pytest.approx(p5)
    assert b.progress(10, 2) == pytest.approx(p5 + (1 - p5) * 5 / 15) and b.progress(20, 2) == 1.0
    p10 = b.progress(10, 2)
    b.accept(Plan(10, 15, 2.0))
    assert b.progress(10, 2) == p10  # continuous at the re-plan
    assert b.progress(12, 2) == pytest.approx(p10 + (1 - p10) * 2 / 5) and b.progress(15, 2) == 1.0
    assert b.progress(9, 2) == pytest.approx(p5 + (1 - p5) * 4 / 15)  # earlier steps keep their lr


def test_replan_up_when_the_machine_gets_faster():
    b = TimeBudget(100, 1000, 5)
    b.start_process(0, 0.0)
    e, got = 0.0, []
    for k in range(1, 11):  # 2 s per step for steps 1-5, then 1 s
        e += 0.0 if k == 1 else (2.0 if k <= 6 else 1.0)
        plan = b.propose(k, e)
        if plan:
            b.accept(plan)
            got.append((plan.at_step, plan.steps, plan.sec_per_step))
    # at 5 (e 8): speed of steps 3-5 = 2 -> 5 + floor(92 * .95 / 2) = 48. At 6 (e 10): 8/4 = 2, finish 10 + 42 * 2
    # = 94: no. At 7 (e 11): 9/5 = 1.8, finish 11 + 41 * 1.8 = 84.8 leaves 15.2 s > 10% of 100 ->
    # 7 + floor(89 * .95 / 1.8) = 53; at 8 (e 12): 10/6, 12 + 45 * 10/6 = 87 -> 8 + floor(88 * .95 * .6) = 58;
    # at 9 (e 13): 11/7, 13 + 49 * 11/7 = 90.0 leaves exactly 10: no; at 10 (e 14): 12/8, 14 + 48 * 1.5 = 86 ->
    # 10 + floor(86 * .95 / 1.5) = 64.
    assert got == [(5, 48, 2.0), (7, 53, 1.8), (8, 58, pytest.approx(10 / 6)), (10, 64, 1.5)]
    b = TimeBudget(100, 60, 5, plans=[Plan(5, 60, 1.0)], window=[0.5] * 10)  # a resumed run, 2x faster now
    b.start_process(5, 5.0)
    assert b.propose(6, 5.5) is None  # the requested 60 steps are planned already: never more


def test_budget_speed_skips_a_slow_start(shards, tmp_path):
    """A slow start (loader workers importing torch beside the first steps: the demo's first 10 steps took
    1.4-9 s, the rest 0.3 s) must not shrink the plan: speed is measured from half-way to the plan step."""
    clock = FakeClock(lambda step: 10.0 if step == 1 else 1.0)  # step 2 ends at 10 s, then 1 s per step
    last = fit(shards, tmp_path / "r", tiny_fit_config(40, ["train.time_budget_s=40"]), on_step=clock.on_step,
               clock=clock)
    plan = json.loads((tmp_path / "r" / "config.json").read_text())["time_budget"]
    # from step 2 (10 s) to step 5 (13 s): 1 s/step; 5 + floor((40 - 13) * 0.95 / 1) = 30
    # (timing from the first step would give 13/4 = 3.25 s/step and 5 + 7 = 12 steps)
    assert plan["plans"] == [{"at_step": 5, "steps": 30, "sec_per_step": 1.0}]
    assert last["step"] == 30 and "stopped_by" not in last


def _straight_and_interrupted(shards, tmp_path, cfg, tick=lambda step: 1.0, at=8):
    """tmp_path/straight: the whole run; tmp_path/split: the same run interrupted (Ctrl-C) after step `at`."""
    straight = FakeClock(tick)
    fit(shards, tmp_path / "straight", cfg, on_step=straight.on_step, clock=straight)
    first = FakeClock(tick)

    def stop(m):
        first.on_step(m)
        if m["step"] == at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(shards, tmp_path / "split", cfg, on_step=stop, clock=first)


def test_budget_resume_keeps_plan_and_spent_time(shards, tmp_path):
    cfg = tiny_fit_config(40, ["train.time_budget_s=20"])
    _straight_and_interrupted(shards, tmp_path, cfg)
    ck = torch.load(tmp_path / "split" / "checkpoints" / "step-0000008.pt", map_location="cpu", weights_only=True)
    assert ck["train_elapsed_s"] == 8.0 and ck["config"]["time_budget"]["plans"] == [
        {"at_step": 5, "steps": 20, "sec_per_step": 1.0}]
    assert ck["budget_window_s"] == [1.0] * 6  # steps 3-8, kept for the resumed run's decisions
    again = FakeClock()
    last = fit(shards, tmp_path / "split", cfg, resume=True, on_step=again.on_step, clock=again)
    assert last["step"] == 20 and last["train_elapsed_s"] == 8.0 + 11
    a, b = _params(tmp_path / "straight" / "model.pt"), _params(tmp_path / "split" / "model.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_data_wait_is_logged_per_step(shards, tmp_path, monkeypatch):
    clock = FakeClock(lambda step: 0.25)  # compute (and logging) of each step: 0.25 s
    real_getitem = FrameDataset.__getitem__

    def slow_getitem(self, i):
        clock.t += 0.5  # the loader takes 0.5 s per frame
        return real_getitem(self, i)

    monkeypatch.setattr(FrameDataset, "__getitem__", slow_getitem)
    fit(shards, tmp_path / "r", tiny_fit_config(3), on_step=clock.on_step, clock=clock)
    log = _log(tmp_path / "r")
    assert [m["data_wait_s"] for m in log] == [0.5, 0.5, 0.5]
    assert [m["step_time_s"] for m in log] == [0.5, 0.5, 0.5]  # the fake clock moves only in the loader here


def test_budget_resume_decides_as_the_uninterrupted_run(shards, tmp_path, monkeypatch):
    """Re-plans after the resume point: the checkpoint keeps the speed window, so with the same step times the
    resumed run makes the same plans and ends bit-for-bit where the uninterrupted one does."""
    monkeypatch.setattr(budget_mod, "SPEED_WINDOW", 4)  # full of 1 s steps before the slow-down in both runs
    cfg = tiny_fit_config(60, ["train.time_budget_s=30"])
    tick = lambda step: 1.0 if step <= 14 else 3.0  # noqa: E731
    _straight_and_interrupted(shards, tmp_path, cfg, tick)
    again = FakeClock(tick)
    fit(shards, tmp_path / "split", cfg, resume=True, on_step=again.on_step, clock=again)
    plans = _plans(tmp_path / "straight")
    assert plans[0] == (5, 29, 1.0) and len(plans) > 2 and plans[1][0] > 14  # re-planned after the slow-down
    assert _plans(tmp_path / "split") == plans
    a, b = _params(tmp_path / "straight" / "model.pt"), _params(tmp_path / "split" / "model.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [m["step"] for m in _log(tmp_path / "split")] == list(range(1, plans[-1][1] + 1))


def test_budget_resume_from_an_older_checkpoint_replays_the_recorded_plans(shards, tmp_path):
    """The interrupted process re-planned after the newest checkpoint it left: the resumed run replays those
    plans (config.json) instead of measuring its own, so the replayed steps are the ones that process logged."""
    run = tmp_path / "r"
    cfg = tiny_fit_config(40, ["train.time_budget_s=20"])
    clock = FakeClock(lambda step: 1.0 if step <= 5 else 3.0)  # the re-plans of the slow-down test

    def killed_after_9(m):
        clock.on_step(m)
        if m["step"] == 9:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(shards, run, cfg, on_step=killed_after_9, clock=clock)
    (run / "checkpoints" / "step-0000009.pt").unlink()  # as if SIGKILLed: the newest left is step 5
    logged = _log(run)
    assert [m["step"] for m in logged] == list(range(1, 10))
    events = []
    quiet = FakeClock()  # the resumed process runs at 1 s/step
    last = fit(shards, run, cfg, resume=True, on_step=quiet.on_step, clock=quiet,
               on_event=lambda k, i: events.append(i) if k == "plan" else None)
    # the plans at 7, 8, 9 are replayed; at 10 the run measures again (1 s/step, 8 s spent at step 10:
    # 12 planned steps would leave 10 s unused -> 10 + floor(12 * .95) = 21)
    assert _plans(run) == [(5, 20, 1.0), (7, 15, 1.4), (8, 13, pytest.approx(10 / 6)), (9, 12, pytest.approx(13 / 7)),
                           (10, 21, 1.0)]
    assert [(e["at_step"], e["replayed"]) for e in events] == [(7, True), (8, True), (9, True), (10, False)]
    log = _log(run)
    assert [m["step"] for m in log] == list(range(1, 22)) and last["step"] == 21  # each step once
    for before, now in zip(logged, log[:9]):
        assert (now["loss"], now["lr"], now["steps_total"]) == (before["loss"], before["lr"], before["steps_total"])


def test_resume_of_a_run_saved_before_replanning_and_thread_counts(shards, tmp_path):
    """Compatibility guard (passes on the old code too): a checkpoint written before issue 22 (one fixed plan
    `planned_steps`, no `thread_choice`) resumes: its plan becomes the first of `plans`, the thread count is
    torch's default (what that run used), and with the plan at the warm-up's end the schedule is unchanged."""
    cfg = tiny_fit_config(40, ["train.time_budget_s=20", "train.warmup_steps=5"])
    _straight_and_interrupted(shards, tmp_path, cfg)
    ck_path = tmp_path / "split" / "checkpoints" / "step-0000008.pt"
    ck = torch.load(ck_path, map_location="cpu", weights_only=True)
    old = ck["config"]
    del old["train"]["threads"], old["thread_choice"], ck["budget_window_s"]
    old["time_budget"] = {"budget_s": 20.0, "requested_steps": 40, "planned_steps": 20, "planned_at_step": 5,
                          "sec_per_step": 1.0}
    torch.save(ck, ck_path)
    (tmp_path / "split" / "config.json").write_text(json.dumps(old))
    again = FakeClock()
    fit(shards, tmp_path / "split", cfg, resume=True, on_step=again.on_step, clock=again)
    saved = json.loads((tmp_path / "split" / "config.json").read_text())
    assert saved["time_budget"]["plans"] == [{"at_step": 5, "steps": 20, "sec_per_step": 1.0}]
    assert saved["thread_choice"]["threads"] == 1 and saved["thread_choice"]["chosen_by"].startswith("torch's default")
    a, b = _params(tmp_path / "straight" / "model.pt"), _params(tmp_path / "split" / "model.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
