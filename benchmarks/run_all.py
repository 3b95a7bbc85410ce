"""Every benchmark behind one entry point, one JSON report (`make bench`).

    python benchmarks/run_all.py --out runs/bench.json [--quick] [--only ingest,lifting,...]

Each benchmark runs in its own process (clean peak-memory numbers) and states its baseline:
  ingest       tritool ingest MB/s vs cp -r of the same files (nuScenes layout, MCAP; 1 and 2 workers)
  mcap_memory  peak RSS of MCAP ingest vs the import baseline, time vs the mcap library's raw iteration
  lifting      tokenizer forward (encoder + lifting), grid vs pillar, time and peak memory
  render       rendering + backward rays/s and peak memory (cpu-small and paper-size planes)
  train_step   one `fit --preset paper` step (4/7 cameras, 320x512, LPIPS) split into encoder, lifting,
               rendering, LPIPS, backward; peak memory; checkpointing on vs off; vs a matmul and the anchor
  eval_export  eval render time per frame vs encode; export frames/s vs JPEG decode alone
  prefill      tokenizer + decoder prefill, triplane tokens vs 160 patch tokens per image
  shard_verify checking shards against their manifest's sha256 (fit/eval/export) vs decoding their images once
  dataloader   training frames/s of the data path (7 real-size JPEG cameras -> 320x512 / 64x96, 0-2 workers)
               vs the full-decode + full-size undistort + INTER_AREA path it replaced
  policy       held-out planning: past-only / patch / triplane / Flex tokens, same policy (time vs patch tokens)
  budget_replan fit's time budget on simulated step times (slow-downs, spikes): finished inside? vs one fixed plan
  fit_busy     cpu-small fit steps/s quiet and beside a spinning process, one thread per core (before issue 22)
               vs fit's default choice now; full runs only (four fit processes: 20-55 s even at --quick size)
  encoder_cost cpu-small fit seconds per step with the pretrained trunks (AlexNet, VGG16; frozen: uncached and
               cached) vs SmallCNN in the same run; full runs only
  physical_ai_av  PhysicalAI-AV ingest (7 cameras, 1920x1080 H.264, JPEG q95) vs PyAV decoding the same MP4s
  lidar_depth  a LiDAR depth label per camera (real DGP / nuScenes sweeps, real sizes) vs decoding its JPEG
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
# --quick is a smoke test (the suite runs it): one intra-op thread where a benchmark takes --threads, since at
# CI sizes a second thread only adds a barrier per op, and on a busy machine each barrier waits for a time slice
# (measured under load 3 on 2 cores, 1 thread vs 2: lifting 8.5 s vs 16.7 s, eval_export 7-10 s vs 19 s).
# The full run keeps its 2.
QUICK_THREADS = ["--threads", "1"]
BENCHES = {
    "ingest": (["ingest.py"], ["--quick"]),
    "mcap_memory": (["mcap_ingest.py"], ["--mb", "5"]),
    "lifting": (["lifting.py"], ["--quick", *QUICK_THREADS]),
    "render": (["render.py"], ["--quick", *QUICK_THREADS]),
    "train_step": (["train_step.py"], ["--quick", *QUICK_THREADS]),
    "eval_export": (["eval_export.py"], ["--quick", *QUICK_THREADS]),
    "prefill": (["prefill.py"], ["--quick"]),
    "shard_verify": (["shard_verify.py"], ["--quick"]),
    "dataloader": (["dataloader.py"], ["--quick"]),
    "policy": (["policy.py"], ["--quick"]),
    "budget_replan": (["budget_replan.py"], ["--quick"]),
    "fit_busy": (["fit_busy.py"], None),  # None: not part of --quick (the suite runs --quick)
    "encoder_cost": (["encoder_cost.py"], None),
    "physical_ai_av": (["physical_ai_av_ingest.py"], ["--quick"]),
    "lidar_depth": (["lidar_depth.py"], ["--repeats", "1"]),
}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="CI-sized configurations (smoke test)")
    ap.add_argument("--only", default=None, help="comma-separated subset")
    a = ap.parse_args(argv)
    names = a.only.split(",") if a.only else [n for n in BENCHES if not (a.quick and BENCHES[n][1] is None)]
    report = {"benchmarks": {}, "quick": a.quick}
    with tempfile.TemporaryDirectory() as t:
        for name in names:
            script, quick_args = BENCHES[name]
            out = Path(t) / f"{name}.json"
            quick = (quick_args or ["--quick"]) if a.quick else []
            cmd = [sys.executable, str(HERE / script[0]), "--out", str(out), *quick]
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True)
            entry = {"command": " ".join(cmd[1:]), "seconds": time.perf_counter() - t0, "returncode": p.returncode}
            if p.returncode == 0 and out.exists():
                entry["result"] = json.loads(out.read_text())
            else:
                entry["stderr_tail"] = p.stderr[-2000:]
            report["benchmarks"][name] = entry
            print(f"{name}: {'ok' if p.returncode == 0 else 'FAILED'} ({entry['seconds']:.0f} s)", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    from tritool.atomic import write_json_atomic

    write_json_atomic(a.out, report)
    return report


if __name__ == "__main__":
    main()
