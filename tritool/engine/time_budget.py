"""fit's wall-clock budget (`train.time_budget_s`, `fit --time-budget-min`): how many steps fit, re-planned as
the measured speed changes, and the cosine schedule that follows the plans.

First plan: the run times its steps until the end of the lr warm-up (at least BUDGET_PROBE_STEPS; the
speed over the second half of that window, so start-up does not count) and sets its step count to what
fits in BUDGET_MARGIN of the rest of the budget at that speed (never more than the requested steps).
Warm-up lr does not depend on the total, so with no later plan the run is exactly `fit --steps <planned>`.

Re-plans: after every later step the speed is the mean duration of the last SPEED_WINDOW steps (start-up
steps of each process left out). When the remaining steps at that speed would end past the budget, or
would leave more than REPLAN_UP_SLACK of the budget unused while fewer than the requested steps are
planned, the remaining steps are planned again the same way. The cosine then continues from where it is
to its floor at the new total (`TimeBudget.progress`: lr stays continuous, and the last planned step ends
the schedule), so a run that slows down still finishes its schedule inside the budget. The hard stop at
the budget stays as a last resort (a machine that slows down faster than the window sees).

Exact resume: every plan (step, total, speed) is recorded (config.json and each checkpoint `time_budget`
`plans`) and the schedule is a function of the recorded plans only. A checkpoint also keeps the speed
window, so a resumed run decides as an uninterrupted one would once its window holds the same step times
(tested with a fake clock). Its first RESUME_SKIP_STEPS steps, the new process's start-up, are not added to
the window, so where the step times changed around the resume its next decisions can differ (they are
recorded all the same, and a later resume replays them). Resuming from an older
checkpoint replays the plans the interrupted process recorded after it (from config.json) instead of
measuring anew, so the replayed steps are the steps that process logged.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

BUDGET_PROBE_STEPS = 5  # steps timed at least before a time budget fixes the step count
BUDGET_MARGIN = 0.95  # a plan uses this fraction of the remaining budget (step times vary on busy machines)
SPEED_WINDOW = 50  # the speed of a re-plan: mean duration of this many recent steps. A shorter one chases the
# noise of a spiky machine (benchmarks/budget_replan.py, 4.5 s spikes in 1 of 15 steps of 0.44 s: 85 plans with
# 20 steps, 59 with 50); with 50 a 3x slow-down at step 1,800 of 1,902 planned still finished inside (599.4 s of 600)
REPLAN_UP_SLACK = 0.10  # plan more steps when this fraction of the whole budget would be left unused
RESUME_SKIP_STEPS = 5  # a resumed process's first steps (start-up) are not added to the speed window


def budget_plan_step(tc) -> int:
    """The step after which a time-budgeted run fixes its step count: the end of the lr warm-up (warm-up
    lr does not depend on the total, so the run equals `--steps <planned>` exactly), at least a few steps
    (with a warm-up shorter than BUDGET_PROBE_STEPS the steps between use the requested total's cosine)."""
    return max(int(tc.warmup_steps), BUDGET_PROBE_STEPS)


def planned_steps(step: int, elapsed_s: float, budget_s: float, sec_per_step: float, max_steps: int,
                  margin: float = BUDGET_MARGIN) -> int:
    """Total steps that fit the budget at the measured speed: step + what the rest of the budget buys,
    never more than the requested steps and never fewer than those already done."""
    left = max(0.0, budget_s - elapsed_s) * margin
    return int(min(max_steps, step + math.floor(left / max(sec_per_step, 1e-9))))


@dataclass(frozen=True)
class Plan:
    at_step: int  # made after this many steps; steps from here on follow it
    steps: int  # the run's total from here on
    sec_per_step: float  # the speed it assumed

    def as_dict(self) -> dict:
        return {"at_step": self.at_step, "steps": self.steps, "sec_per_step": self.sec_per_step}


class TimeBudget:
    """The plans of one time-budgeted run and the speed measurements that make them (see module doc).

    `propose(step, elapsed)` after each step says which plan (if any) the measurements call for; `accept`
    makes it the run's (under DDP every rank accepts rank 0's proposal)."""

    def __init__(self, budget_s: float, requested_steps: int, plan_step: int, plans=(), window=(), replay=()):
        self.budget_s, self.requested, self.plan_step = float(budget_s), int(requested_steps), int(plan_step)
        self.plans: list[Plan] = list(plans)
        self.window: deque[float] = deque((float(x) for x in window), maxlen=SPEED_WINDOW)
        self.replay: list[Plan] = [p for p in replay if not self.plans or p.at_step > self.plans[-1].at_step]
        self._last_elapsed = 0.0
        self._skip_until = 0

    # ---------------------------------------------------------------------------------------------- records

    @classmethod
    def from_record(cls, record: dict, plan_step: int, start: int, window=(), later: dict | None = None,
                    where=None) -> "TimeBudget":
        """From the `time_budget` record of a checkpoint at step `start` (one-line error when it is not a
        valid one); `later` is config.json's record, whose plans after the checkpoint's are replayed when
        it continues the same plans (else it is ignored: another run wrote it, or it was edited)."""
        from tritool.errors import TritoolError

        try:
            budget_s, requested = float(record["budget_s"]), int(record["requested_steps"])
            plans = _plans(record, requested, upto=start)
            window = [float(x) for x in window][-SPEED_WINDOW:]
        except (KeyError, TypeError, ValueError) as e:
            raise TritoolError(f"the checkpoint's time_budget record is not valid ({type(e).__name__}: {e})",
                               where) from None
        replay = []
        if later is not None:
            try:
                newer = _plans(later, requested)
            except (KeyError, TypeError, ValueError):
                newer = []
            if newer[:len(plans)] == plans and all(p.at_step > start for p in newer[len(plans):]):
                replay = newer[len(plans):]
        return cls(budget_s, requested, plan_step, plans, window, replay)

    def record(self, pending: bool = False) -> dict:
        """The plans made so far; `pending` adds those still to be replayed."""
        plans = self.plans + (self.replay if pending else [])
        return {"budget_s": self.budget_s, "requested_steps": self.requested, "plans": [p.as_dict() for p in plans]}

    @property
    def total(self) -> int:
        return self.plans[-1].steps if self.plans else self.requested

    # ---------------------------------------------------------------------------------------------- schedule

    def progress(self, step: int, warmup: int) -> float:
        """Cosine progress (0 at the end of the warm-up, 1 at the run's end) of step index `step`: linear in
        the step between plans, each plan taking the progress reached at its step to 1 at its total."""
        seg_start, seg_total, p0 = warmup, self.requested, 0.0
        for plan in self.plans:
            if plan.at_step > step:
                break
            p0 = _along(plan.at_step, seg_start, seg_total, p0)
            seg_start, seg_total = plan.at_step, plan.steps
        return _along(step, seg_start, seg_total, p0)

    # ---------------------------------------------------------------------------------------------- measuring

    def start_process(self, start: int, elapsed: float) -> None:
        """A process starts (or resumes) at `start` steps and `elapsed` budget seconds: its first steps are
        start-up (loader workers importing torch beside them) and are not speed samples."""
        self._last_elapsed = float(elapsed)
        if start < self.plan_step:
            self._skip_until = start + max(1, (self.plan_step - start) // 2)
        else:
            self._skip_until = start + RESUME_SKIP_STEPS

    def propose(self, step: int, elapsed: float) -> Plan | None:
        """After step `step` ended at `elapsed` budget seconds: the plan to make now, or None."""
        duration, self._last_elapsed = elapsed - self._last_elapsed, elapsed
        if step > self._skip_until:
            self.window.append(duration)
        if self.replay:  # plans an interrupted process recorded after our checkpoint: follow them
            return self.replay[0] if self.replay[0].at_step == step else None
        if step < self.plan_step or not self.window:
            return None
        speed = self.speed()
        if self.plans:
            finish = elapsed + (self.total - step) * speed
            slow = finish > self.budget_s
            fast = self.total < self.requested and self.budget_s - finish > REPLAN_UP_SLACK * self.budget_s
            if not (slow or fast):
                return None
        n = planned_steps(step, elapsed, self.budget_s, speed, self.requested)
        if self.plans and n == self.total:
            return None
        return Plan(step, n, speed)

    def speed(self) -> float:
        return sum(self.window) / len(self.window)

    def accept(self, plan: Plan) -> None:
        if self.replay and self.replay[0].at_step == plan.at_step:
            self.replay.pop(0)
        self.plans.append(plan)


def _along(step: int, seg_start: int, seg_total: int, p0: float) -> float:
    return min(1.0, p0 + (1.0 - p0) * (step - seg_start) / max(1, seg_total - seg_start))


def _plans(record: dict, requested: int, upto: int | None = None) -> list[Plan]:
    """A record's plans, checked (made at increasing steps, each total between its step and the requested
    steps; none after `upto`); ValueError otherwise. A record from before re-planning ({planned_steps,
    planned_at_step, sec_per_step}) is its one plan."""
    if "plans" in record:
        if not isinstance(record["plans"], list):
            raise ValueError("plans is not a list")
        plans = [Plan(int(p["at_step"]), int(p["steps"]), float(p["sec_per_step"])) for p in record["plans"]]
    elif record.get("planned_steps") is not None:
        plans = [Plan(int(record["planned_at_step"]), int(record["planned_steps"]), float(record["sec_per_step"]))]
    else:
        plans = []
    prev = 0
    for p in plans:
        if not (prev < p.at_step <= p.steps <= requested) or (upto is not None and p.at_step > upto):
            raise ValueError(f"plan {p.as_dict()} does not follow the plans before it / the requested {requested} steps")
        prev = p.at_step
    return plans
