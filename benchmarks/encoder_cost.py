"""What each image encoder costs a cpu-small training step: `fit` seconds per step with SmallCNN (the baseline,
run in the same invocation) and the ImageNet-pretrained trunks (AlexNet to conv2, VGG16 to conv3_3 / conv4_3,
frozen; optionally fine-tuned), on one scene of the bundled sample.

    python benchmarks/encoder_cost.py --out r.json [--steps 60] [--threads 2] [--encoders small_cnn,vgg16,...]
    python benchmarks/encoder_cost.py --quick --out q.json        # a smoke run: tiny model, 12 steps

Each encoder is one `python -m tritool fit` process on the scene synth-0000 (8 frames, 7 cameras), every step
logged. A frozen trunk computes each image's features once and caches them (model/encoders.py), so its first
steps (a frame not seen before: `uncached_s`, the mean over steps 1-8) cost more than the later ones
(`cached_s`: the median over the steps after the 16th, when every frame has been seen). A fleet-sized run sees a
frame a few times at most and pays something between the two. Ratios are to SmallCNN's median step, measured
in the same invocation; the process's CPU seconds (all threads, rusage; they include its start-up, ~5 s of imports)
per step are reported beside the wall time, since on a shared machine they stay meaningful when wall time does not.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENCODERS = {
    "small_cnn": [],
    "alexnet": ["encoder.backbone=alexnet", "encoder.weights=cache"],
    "vgg16": ["encoder.backbone=vgg16", "encoder.weights=cache"],
    "vgg16_conv4": ["encoder.backbone=vgg16", "encoder.cut=conv4_3", "encoder.weights=cache"],
    "vgg16_finetune": ["encoder.backbone=vgg16", "encoder.weights=cache", "encoder.freeze=false"],
}
QUICK_SET = ["image_hw=[16,24]", "feat_dim=8", "grid.sx=8", "grid.sy=8", "grid.sz=4", "encoder.out_channels=8",
             "lifting.dim=8", "lifting.heads=2", "lifting.ffn_dim=16", "lifting.pillar_points=2",
             "render.n_samples=8", "render.decoder_hidden=16", "render.background_hidden=8", "train.rays_per_step=64"]


def run_case(shards: Path, work: Path, name: str, sets: list[str], a) -> dict:
    run = work / name
    cmd = [sys.executable, "-m", "tritool", "fit", "--data", str(shards), "--out", str(run), "--preset", a.preset,
           "--steps", str(a.steps), "--threads", str(a.threads), "--set", "train.log_every=1",
           "--set", "train.num_workers=0", "--set", "train.checkpoint_every=100000", "--no-verify"]
    for s in [*sets, *(QUICK_SET if a.quick else [])]:
        cmd += ["--set", s]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        return {"name": name, "error": p.stderr[-1500:]}
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    times = [r["step_time_s"] for r in rows if "step_time_s" in r]
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return {"name": name, "sets": sets, "steps": len(times), "uncached_s": statistics.mean(times[:8]),
            "cached_s": statistics.median(times[16:]) if len(times) > 16 else None,
            "median_s": statistics.median(times), "process_wall_s": wall, "process_cpu_s": cpu,
            "process_cpu_s_per_step": cpu / max(1, len(times))}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--preset", default="cpu-small")
    ap.add_argument("--encoders", default="small_cnn,alexnet,vgg16,vgg16_conv4")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    if a.quick:
        a.steps, a.threads, a.encoders = 12, 1, "small_cnn,vgg16"
    names = [e for e in a.encoders.split(",") if e]
    unknown = sorted(set(names) - set(ENCODERS))
    if unknown or names[0] != "small_cnn":
        raise SystemExit(f"error: encoders from {sorted(ENCODERS)}, small_cnn first (the baseline); got {names}")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shards = work / "shards"
        subprocess.run([sys.executable, "-m", "tritool", "ingest", str(ROOT / "sample_data" / "nuscenes"),
                        "--out", str(shards), "--scenes", "synth-0000"], check=True, capture_output=True)
        results = [run_case(shards, work, n, ENCODERS[n], a) for n in names]
    base = results[0]
    for r in results:
        if "error" not in r and "error" not in base:
            r["ratio_median_to_small_cnn"] = r["median_s"] / base["median_s"]
            r["ratio_process_cpu_to_small_cnn"] = r["process_cpu_s_per_step"] / base["process_cpu_s_per_step"]
    report = {"preset": a.preset, "threads": a.threads, "steps": a.steps, "loadavg_start": os.getloadavg(),
              "results": results}
    text = json.dumps(report, indent=1)
    if a.out:
        from tritool.atomic import write_json_atomic

        write_json_atomic(a.out, report)
    print(text)
    return report


if __name__ == "__main__":
    main()
