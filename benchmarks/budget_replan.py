"""fit's time budget on simulated machines: does the schedule finish inside the budget when the speed changes?

    python benchmarks/budget_replan.py [--budget-s 600] [--steps 2400] [--warmup 50] [--window 50] [--out r.json]

Step times come from named scenarios (below), not from a model: each step's duration is fed to the same
`TimeBudget` fit uses (tritool/engine/time_budget.py: propose / accept after every step, the hard stop at the
budget), so this measures the planning rule, in milliseconds. For each scenario: the steps run, the planned
total at the end, whether the cosine finished (progress 1 at the last step) or the hard stop cut it, the
elapsed budget, the number of plans, and the baseline: the rule before issue 22 (one plan at the warm-up,
then the hard stop), on the same step times.
"""

from __future__ import annotations

import argparse
import random
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tritool.engine import time_budget as budget_mod  # noqa: E402
from tritool.engine.time_budget import TimeBudget, budget_plan_step  # noqa: E402


def scenarios(seed: int) -> dict:
    rng = random.Random(seed)
    return {
        "steady 0.3 s": lambda s: 0.3,
        "issue 22 demo: 0.457 s warm-up, then 0.52 s": lambda s: 0.457 if s < 50 else 0.52,
        "3x slower from step 600": lambda s: 0.3 if s < 600 else 0.9,
        "3x slower from step 1800": lambda s: 0.3 if s < 1800 else 0.9,
        "spikes: 4.5 s in 1 of 15 steps of 0.44 s": lambda s: 4.5 if rng.random() < 1 / 15 else 0.44,
        "uniform noise 0.2-0.6 s": lambda s: rng.uniform(0.2, 0.6),
        "busy until step 400 (0.9 s), then 0.3 s": lambda s: 0.9 if s < 400 else 0.3,
        "slow start: 9 s for 10 steps": lambda s: 9.0 if s < 10 else 0.3,
    }


class _Tc:
    def __init__(self, warmup):
        self.warmup_steps = warmup


def simulate(step_time, budget_s: float, steps: int, warmup: int, replan: bool) -> dict:
    """One run's planning on the given step times (replan=False: the pre-issue-22 rule, one plan)."""
    plan_step = budget_plan_step(_Tc(warmup))
    b = TimeBudget(budget_s, steps, plan_step)
    b.start_process(0, 0.0)
    elapsed, step, stopped = 0.0, 0, False
    while step < b.total:
        elapsed += step_time(step)
        step += 1
        if replan or not b.plans:  # the old rule: no proposal after its one plan
            plan = b.propose(step, elapsed)
            if plan is not None:
                b.accept(plan)
        if elapsed >= budget_s and step < b.total:
            stopped = True
            break
    return {"steps": step, "planned": b.total, "finished_schedule": not stopped and b.progress(step, warmup) == 1.0,
            "stopped_by_budget": stopped, "elapsed_s": round(elapsed, 2), "plans": len(b.plans),
            "first_plan": b.plans[0].steps if b.plans else None}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget-s", type=float, default=600.0)
    ap.add_argument("--steps", type=int, default=2400)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window", type=int, default=budget_mod.SPEED_WINDOW, help="steps of the speed mean (fit's: %(default)s)")
    ap.add_argument("--quick", action="store_true", help="same scenarios (they take milliseconds)")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    budget_mod.SPEED_WINDOW = a.window
    results = {}
    for name in scenarios(a.seed):
        new = simulate(scenarios(a.seed)[name], a.budget_s, a.steps, a.warmup, replan=True)
        old = simulate(scenarios(a.seed)[name], a.budget_s, a.steps, a.warmup, replan=False)
        results[name] = {"replanning": new, "baseline_one_plan": old}
        print(f"{name:45s} re-planning: {new['steps']:5d} steps, {'finished' if new['finished_schedule'] else 'CUT'} "
              f"at {new['elapsed_s']:6.1f} s, {new['plans']:3d} plans | one plan: {old['steps']:5d} of "
              f"{old['planned']:5d}, {'finished' if old['finished_schedule'] else 'cut'} at {old['elapsed_s']:6.1f} s",
              file=sys.stderr)
    report = {"benchmark": "budget_replan", "budget_s": a.budget_s, "requested_steps": a.steps, "warmup": a.warmup,
              "window": a.window, "seed": a.seed, "results": results,
              "all_finished_inside": all(r["replanning"]["finished_schedule"] and r["replanning"]["elapsed_s"] <= a.budget_s
                                         for r in results.values())}
    if a.out:
        from tritool.atomic import write_json_atomic

        write_json_atomic(a.out, report)
    return report


if __name__ == "__main__":
    main()
