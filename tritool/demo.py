"""`make demo`: the whole pipeline on the bundled sample_data/ (python -m tritool.demo --out runs/demo).

Runs the same `tritool` commands a user would type (printed before each runs), and skips steps whose
outputs already exist, so a killed demo resumes where it stopped.

fit runs under a wall-clock budget (DEMO_FIT_BUDGET_MIN) so that the whole demo stays under 15 minutes on a
machine 2-3x slower than this project's: the budget plans the step count after the warm-up and re-plans it as
the speed changes (~1,900 cpu-small steps fit on this project's machine, ~800-1,100 on the slower one; the
measurements are in docs/decisions.md, "The demo's fit budget").
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEMO_FIT_BUDGET_MIN = 10.0
UNSTARTED_RUN = {"config.json", "metrics.jsonl", "checkpoints"}  # all a run killed before its first checkpoint has


def run(args: list[str]) -> None:
    cmd = ["tritool", *args]
    print(f"\n$ {shlex.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tritool", *args], check=True)
    print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)


def fit_args(shards: Path, run_dir: Path, steps: int | None, budget_min: float) -> list[str]:
    """The demo's fit command: --resume when a checkpoint exists, else a new run under the time budget. A
    run killed before its first checkpoint (nothing to resume; fit refuses to overwrite it) is removed
    first, but only when it holds nothing else."""
    ckpts = run_dir / "checkpoints"
    if ckpts.is_dir() and any(ckpts.glob("*.pt")):
        return ["fit", "--data", str(shards), "--out", str(run_dir), "--resume"]
    if run_dir.is_dir() and {p.name for p in run_dir.iterdir()} <= UNSTARTED_RUN:
        print(f"\n{run_dir} holds a run stopped before its first checkpoint; starting it again", flush=True)
        shutil.rmtree(run_dir)
    return ["fit", "--data", str(shards), "--out", str(run_dir), "--preset", "cpu-small",
            *(["--steps", str(steps)] if steps else []), "--time-budget-min", f"{budget_min:g}"]


def heldout_verdict(metrics_path: Path, cam_set: str = "7", resolution: str = "64x96") -> list[str]:
    """The demo's last word: the triplane on the held-out scene against copying the previous frame (on the same
    images: a log's first frame has none) and against the equal-budget and mean-colour floors, from
    eval-recon's metrics.json."""
    import json

    try:
        doc = json.loads(Path(metrics_path).read_text())
    except (OSError, ValueError):
        return [f"(no metrics at {metrics_path})"]
    rows = {r["method"]: r for r in doc.get("summary", [])
            if str(r.get("cam_set")) == cam_set and r.get("resolution") == resolution}
    if not {"triplane", "previous_frame", "equal_budget"} <= set(rows):
        return [f"(metrics.json has no {cam_set}-camera {resolution} rows)"]
    prev = rows["previous_frame"]
    same = prev.get("triplane_same_images", {})
    tri_p, prev_p = float(same.get("psnr_mean", "nan")), float(prev["psnr_mean"])
    lead = tri_p - prev_p
    scenes = ", ".join(doc.get("heldout_scenes") or doc.get("scenes") or [])
    return [
        f"\nheld-out scene {scenes} (never trained on), {cam_set} cameras at {resolution}, the {prev['images']} images "
        f"that have a previous frame:",
        f"  triplane        {tri_p:6.2f} dB / {float(same.get('ssim_mean', 'nan')):.3f} SSIM",
        f"  previous frame  {prev_p:6.2f} dB / {float(prev['ssim_mean']):.3f} SSIM (copying the frame 0.1 s before)",
        f"  -> the triplane {'beats' if lead > 0 else 'does not beat'} copying the previous frame ({lead:+.2f} dB)",
        f"  equal budget    {float(rows['equal_budget']['psnr_mean']):6.2f} dB (bicubic from as many floats as the "
        f"triplane's {doc.get('triplane_floats', 0):,}; all {rows['equal_budget']['images']} images), mean colour "
        f"{float(rows['mean_colour']['psnr_mean']):.2f} dB",
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("runs/demo"))
    ap.add_argument("--data", type=Path, default=REPO / "sample_data" / "nuscenes")
    ap.add_argument("--steps", type=int, default=None, help="fit steps (default: the cpu-small preset's)")
    ap.add_argument("--time-budget-min", type=float, default=DEMO_FIT_BUDGET_MIN,
                    help="wall-clock budget of fit (the step count that fits is planned after the warm-up, "
                         "re-planned as the speed changes)")
    a = ap.parse_args(argv)
    out = a.out
    shards, run_dir, tokens, report = out / "shards", out / "run", out / "tokens", out / "report"
    t0 = time.perf_counter()
    try:
        run(["ingest", str(a.data), "--out", str(shards), "--val-scenes", "synth-0002"])
        run(["inspect", str(shards)])
        if not (run_dir / "model.pt").exists():
            run(fit_args(shards, run_dir, a.steps, a.time_budget_min))
        run(["eval-recon", str(run_dir), "--data", str(shards), "--cams", "4", "--cams", "7",
             "--resolution", "64x96,128x192", "--report", str(report), "--out", str(out / "eval")])
        run(["export-tokens", str(run_dir), "--data", str(shards), "--out", str(tokens), "--patch", "8,8,4"])
        run(["tokens-info", "--patch", "8,8,8", "--halfplane", "--cams", "4"])
        run(["view", str(shards), "--run", str(run_dir), "--tokens", str(tokens), "--scenes", "synth-0002",
             "--out", str(out / "demo.rrd")])
    except subprocess.CalledProcessError as e:
        print(f"demo step failed with exit code {e.returncode}", file=sys.stderr)
        return e.returncode
    for line in heldout_verdict(out / "eval" / "metrics.json"):
        print(line)
    print(f"\ndemo done in {(time.perf_counter() - t0) / 60:.1f} min: report {report / 'index.html'}, "
          f"metrics {out / 'eval' / 'metrics.json'}, tokens {tokens}, Rerun recording {out / 'demo.rrd'} "
          f"(tritool view ... --serve, or rerun {out / 'demo.rrd'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
