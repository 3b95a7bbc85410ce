"""`make demo`: the whole pipeline on the bundled sample_data/ (python -m tritool.demo --out runs/demo).

Runs the same `tritool` commands a user would type (printed before each runs), and skips steps whose
outputs already exist, so a killed demo resumes where it stopped.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run(args: list[str]) -> None:
    cmd = ["tritool", *args]
    print(f"\n$ {shlex.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tritool", *args], check=True)
    print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("runs/demo"))
    ap.add_argument("--data", type=Path, default=REPO / "sample_data" / "nuscenes")
    ap.add_argument("--steps", type=int, default=None, help="fit steps (default: the cpu-small preset's)")
    a = ap.parse_args(argv)
    out = a.out
    shards, run_dir, tokens, report = out / "shards", out / "run", out / "tokens", out / "report"
    t0 = time.perf_counter()
    try:
        run(["ingest", str(a.data), "--out", str(shards), "--val-scenes", "synth-0002"])
        run(["inspect", str(shards)])
        if not (run_dir / "model.pt").exists():
            resume = ["--resume"] if (run_dir / "checkpoints").exists() and any((run_dir / "checkpoints").iterdir()) else []
            steps = ["--steps", str(a.steps)] if a.steps and not resume else []
            run(["fit", "--data", str(shards), "--out", str(run_dir), "--preset", "cpu-small", *steps, *resume])
        run(["eval-recon", str(run_dir), "--data", str(shards), "--cams", "4", "--cams", "7",
             "--resolution", "64x96,128x192", "--report", str(report), "--out", str(out / "eval")])
        run(["export-tokens", str(run_dir), "--data", str(shards), "--out", str(tokens), "--patch", "8,8,4"])
        run(["tokens-info", "--patch", "8,8,8", "--halfplane", "--cams", "4"])
    except subprocess.CalledProcessError as e:
        print(f"demo step failed with exit code {e.returncode}", file=sys.stderr)
        return e.returncode
    print(f"\ndemo done in {(time.perf_counter() - t0) / 60:.1f} min: report {report / 'index.html'}, "
          f"metrics {out / 'eval' / 'metrics.json'}, tokens {tokens}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
