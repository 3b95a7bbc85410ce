"""cpu-small `fit` steps/s on a quiet machine and beside busy processes, with the thread count fit used before
issue 22 (torch's default: one per core) and with fit's default choice now (engine/threads.py), in one run.

    python benchmarks/fit_busy.py --out r.json [--steps 60] [--busy 1] [--nice 0] [--pin] [--repeats 1]
                                  [--policies before,after,passive,one]
    python benchmarks/fit_busy.py --quick --out q.json          # CI size (benchmarks/run_all.py --quick)

Each case is one `python -m tritool fit` process, as a user starts it, with OMP_NUM_THREADS unset so the
default is fit's own: `before` passes `--threads <cores>` (what torch picks by itself, and what the Makefile's
OMP_NUM_THREADS=2 gave on this project's 2-core machines before issue 22), `after` passes nothing; the
optional `passive` is `before` with OMP_WAIT_POLICY=PASSIVE in fit's environment (libgomp threads sleep at
barriers instead of spinning; it has to be set before torch loads libgomp) and `one` is `--threads 1`. The data is the bundled
sample scene synth-0000 (7 cameras), cpu-small preset (quick: a tiny model, 64 rays), every step logged.
A busy case starts `--busy` processes that spin in pure Python (`nice --nice`, each on its own CPU with
`--pin`) half a second before fit and stops them when it ends, so fit's start-up probe sees them.

Speed: steps/s over the steps after the first `--skip` (start-up: loader workers importing torch), from
metrics.jsonl `train_elapsed_s`; the median, p90 and max of `step_time_s` show the spikes. Ratios, all from
this run: after / before per load (the baseline is `before` measured beside it), and busy / quiet per
policy. With --repeats R the four cases run R times interleaved and the steps/s are medians.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
QUICK_SET = ["image_hw=[16,24]", "feat_dim=8", "grid.sx=8", "grid.sy=8", "grid.sz=4", "encoder.out_channels=8",
             "encoder.width=8", "lifting.dim=8", "lifting.heads=2", "lifting.ffn_dim=16", "lifting.pillar_points=2",
             "render.n_samples=8", "render.decoder_hidden=16", "render.background_hidden=8",
             "train.rays_per_step=64", "train.num_workers=0"]


def start_spinners(n: int, nice: int, pin: bool) -> list[subprocess.Popen]:
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    procs = []
    for i in range(n):
        def pre(i=i):
            if nice:
                os.nice(nice)
            if pin and cpus:
                os.sched_setaffinity(0, {cpus[i % len(cpus)]})
        procs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=pre))
    return procs


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        p.wait(timeout=10)


def run_case(shards: Path, work: Path, name: str, threads: int | None, extra_env: dict, busy: int, a) -> dict:
    run = work / name
    cmd = [sys.executable, "-m", "tritool", "fit", "--data", str(shards), "--out", str(run), "--preset", "cpu-small",
           "--steps", str(a.steps), "--set", "train.log_every=1", "--set", f"train.checkpoint_every={a.steps + 1}"]
    for o in (QUICK_SET if a.quick else []):
        cmd += ["--set", o]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
    env.update(extra_env)
    load_before = os.getloadavg()
    spinners = start_spinners(busy, a.nice, a.pin) if busy else []
    try:
        if spinners:
            time.sleep(0.5)
        t0 = time.perf_counter()
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=a.timeout)
        wall = time.perf_counter() - t0
    finally:
        stop(spinners)
    if p.returncode != 0:
        raise SystemExit(f"{name}: fit failed ({p.returncode}): {p.stderr[-2000:]}")
    log = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    cfg = json.loads((run / "config.json").read_text())
    skip = min(a.skip, len(log) - 2)
    steady = log[skip:]
    span = steady[-1]["train_elapsed_s"] - log[skip - 1]["train_elapsed_s"] if skip else steady[-1]["train_elapsed_s"]
    times = sorted(m["step_time_s"] for m in steady)
    return {"case": name, "busy_processes": busy, "threads_asked": threads, "env": extra_env,
            "threads": cfg["thread_choice"]["threads"],
            "thread_choice": cfg["thread_choice"], "steps_timed": len(steady), "steps_per_s": len(steady) / span,
            "step_time_s_median": statistics.median(times), "step_time_s_p90": times[int(0.9 * (len(times) - 1))],
            "step_time_s_max": times[-1], "wall_s": wall, "load_avg_before": load_before}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--steps", type=int, default=None, help="fit steps per case (default 60; quick 4)")
    ap.add_argument("--skip", type=int, default=None, help="start-up steps not timed (default 10; quick 1)")
    ap.add_argument("--busy", type=int, default=1, help="spinning processes in the busy cases")
    ap.add_argument("--nice", type=int, default=0, help="their nice level (the issue's case: 19)")
    ap.add_argument("--pin", action="store_true", help="pin each spinner to one CPU")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--policies", default="before,after", help="of before, after, passive, one")
    ap.add_argument("--quick", action="store_true", help="CI size: tiny model, 4 steps")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per fit")
    a = ap.parse_args(argv)
    a.steps = a.steps or (4 if a.quick else 60)
    a.skip = a.skip if a.skip is not None else (1 if a.quick else 10)
    sys.path.insert(0, str(ROOT))
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.data.sources import open_source
    from tritool.machine import cores_per_process

    cores = cores_per_process()
    known = {"before": (cores, {}), "after": (None, {}), "passive": (cores, {"OMP_WAIT_POLICY": "PASSIVE"}),
             "one": (1, {})}
    policies = a.policies.split(",")
    if not {"before", "after"} <= set(policies) or not set(policies) <= set(known):
        ap.error(f"--policies: before and after, and any of {sorted(known)}")
    uptime_start = os.getloadavg()
    results = []
    with tempfile.TemporaryDirectory() as t:
        work = Path(t)
        ingest(open_source(ROOT / "sample_data" / "nuscenes", "nuscenes", scenes=["synth-0000"]), work / "s",
               IngestOptions(command="bench"))
        for r in range(a.repeats):
            for load, busy in (("quiet", 0), ("busy", a.busy)):
                for policy in policies:
                    threads, extra_env = known[policy]
                    res = run_case(work / "s", work, f"{load}-{policy}-{r}", threads, extra_env, busy, a)
                    res.update(load=load, policy=policy, repeat=r)
                    results.append(res)
                    print(f"{load:5s} {policy:7s} {res['threads']} thread(s): {res['steps_per_s']:.2f} steps/s, "
                          f"step median {res['step_time_s_median']:.3f} s, p90 {res['step_time_s_p90']:.3f}, "
                          f"max {res['step_time_s_max']:.3f} (probe: {res['thread_choice']})", file=sys.stderr,
                          flush=True)

    def sps(load, policy):
        return statistics.median(x["steps_per_s"] for x in results if x["load"] == load and x["policy"] == policy)

    summary = {load: {**{f"{p}_steps_per_s": sps(load, p) for p in policies},
                      **{f"{p}_over_before": sps(load, p) / sps(load, "before") for p in policies if p != "before"}}
               for load in ("quiet", "busy")}
    summary["busy_over_quiet"] = {p: sps("busy", p) / sps("quiet", p) for p in policies}
    report = {"benchmark": "fit_busy", "baseline": f"before: --threads {cores} (one per core, torch's default)",
              "cores": cores, "steps": a.steps, "skip": a.skip, "busy": a.busy, "nice": a.nice, "pin": a.pin,
              "quick": a.quick, "summary": summary, "results": results, "load_avg_at_start": uptime_start,
              "load_avg_at_end": os.getloadavg()}
    for load in ("quiet", "busy"):
        s = summary[load]
        print(f"{load}: " + ", ".join(f"{p} {s[f'{p}_steps_per_s']:.2f} steps/s" for p in policies) + "; over before: "
              + ", ".join(f"{p} {s[f'{p}_over_before']:.2f}" for p in policies if p != "before"), file=sys.stderr)
    print("busy/quiet: " + ", ".join(f"{p} {v:.2f}" for p, v in summary["busy_over_quiet"].items()), file=sys.stderr)
    if a.out:
        from tritool.atomic import write_json_atomic

        write_json_atomic(a.out, report)
    return report


if __name__ == "__main__":
    main()
