"""fit's wall-clock budget (issue 16.6) and its data-wait log: a fake clock makes step times exact, so the
plan, the stop and the resume are checked step for step."""

import json

import pytest
import torch

from tests.data.fixtures import FakeSource
from tests.engine_fixtures import tiny_fit_config
from tritool.data.dataset import FrameDataset
from tritool.data.ingest import IngestOptions, ingest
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
    assert saved["time_budget"] == {"budget_s": 20.0, "requested_steps": 40, "planned_steps": 20,
                                    "planned_at_step": 5, "sec_per_step": 1.0}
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


def test_budget_stops_a_run_that_slows_down(shards, tmp_path):
    clock = FakeClock(lambda step: 1.0 if step <= 5 else 3.0)  # planned at 1 s/step, then 3 s/step
    last = fit(shards, tmp_path / "r", tiny_fit_config(40, ["train.time_budget_s=20"]), on_step=clock.on_step,
               clock=clock)
    # elapsed at step k: min(k-1, 5) + 3*(k-6) for k > 6 -> 20 s at step 11
    assert last["step"] == 11 and last["stopped_by"] == "time_budget" and last["steps_total"] == 20
    final = torch.load(tmp_path / "r" / "model.pt", map_location="cpu", weights_only=True)
    assert final["step"] == 11 and final["config"]["stopped_by"] == "time_budget"
    assert final["config"]["stopped_at_step"] == 11
    assert _log(tmp_path / "r")[-1]["step"] == 11


def test_budget_speed_skips_a_slow_start(shards, tmp_path):
    """A slow start (loader workers importing torch beside the first steps: the demo's first 10 steps took
    1.4-9 s, the rest 0.3 s) must not shrink the plan: speed is measured from half-way to the plan step."""
    clock = FakeClock(lambda step: 10.0 if step == 1 else 1.0)  # step 2 ends at 10 s, then 1 s per step
    last = fit(shards, tmp_path / "r", tiny_fit_config(40, ["train.time_budget_s=40"]), on_step=clock.on_step,
               clock=clock)
    plan = json.loads((tmp_path / "r" / "config.json").read_text())["time_budget"]
    # from step 2 (10 s) to step 5 (13 s): 1 s/step; 5 + floor((40 - 13) * 0.95 / 1) = 30
    # (timing from the first step would give 13/4 = 3.25 s/step and 5 + 7 = 12 steps)
    assert plan["sec_per_step"] == 1.0 and plan["planned_steps"] == 30
    assert last["step"] == 30 and "stopped_by" not in last


def test_budget_resume_keeps_plan_and_spent_time(shards, tmp_path):
    cfg = tiny_fit_config(40, ["train.time_budget_s=20"])
    straight = FakeClock()
    fit(shards, tmp_path / "straight", cfg, on_step=straight.on_step, clock=straight)
    first = FakeClock()

    def stop_at_8(m):
        first.on_step(m)
        if m["step"] == 8:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(shards, tmp_path / "split", cfg, on_step=stop_at_8, clock=first)
    ck = torch.load(tmp_path / "split" / "checkpoints" / "step-0000008.pt", map_location="cpu", weights_only=True)
    assert ck["train_elapsed_s"] == 8.0 and ck["config"]["time_budget"]["planned_steps"] == 20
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
