"""Tokenizer forward benchmark: ImageEnc + lifting (images -> triplane), per preset and lifting variant.

    python benchmarks/lifting.py --out result.json                 # cpu-small and paper, grid and pillar
    python benchmarks/lifting.py --quick --out quick.json          # CI size: cpu-small only
    python benchmarks/lifting.py --preset paper --variant pillar --out p.json

Every case runs in its own subprocess so its peak memory is its own: ru_maxrss of that process (CPU;
includes the Python/torch runtime and the weights, reported separately as `rss_after_build_mb`) or
torch.cuda.max_memory_allocated (GPU). Forward time is the median of `--repeats` runs after one
warm-up, under torch.inference_mode, split into encoder and lifting (medians of each), plus the minimum
(least disturbed when other processes share the cores). A 1024^3 matmul timed in the same process just
before every forward is the baseline (`ratio_to_matmul`, median of per-run ratios), so numbers from busy
or different machines compare.

Rig: 7 cameras (front wide, front tele, front-left/right, rear-left/right, rear) at the preset's image
size, or --cameras / --hw to change it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

from tritool.bench.harness import run_case_subprocess

ROOT = Path(__file__).resolve().parents[1]
PAPER_REFERENCE = {
    "targets_2_threads": {"paper_pillar_forward_s": 3.0, "paper_pillar_peak_gb": 2.0, "dense_grid_peak_gb": 4.0},
    "public_reimplementation": {"forward_s": 30.0, "peak_gb": 2.1},
    "paper_lifting_params": 6_500_000,
}

# (yaw degrees, horizontal field of view degrees) per camera; the first n are used.
RIG_7 = [(0, 120), (0, 30), (55, 90), (-55, 90), (125, 90), (-125, 90), (180, 90)]


def make_rig(n: int, hw: tuple[int, int]):
    """K (1, n, 3, 3), T_ego_cam (1, n, 4, 4) float32 tensors for n cameras around the ego at image size hw."""
    import numpy as np
    import torch

    from tritool.geometry.camera import R_WAYMOCAM_CVCAM, make_K
    from tritool.geometry.se3 import make_T

    H, W = hw
    Ks, Ts = [], []
    for i in range(n):
        yaw, hfov = RIG_7[i % len(RIG_7)]
        f = (W / 2) / math.tan(math.radians(hfov) / 2)
        Ks.append(make_K(f, f, (W - 1) / 2, (H - 1) / 2))
        a = math.radians(yaw)
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        Ts.append(make_T(Rz @ R_WAYMOCAM_CVCAM, [1.5 * math.cos(a), 0.9 * math.sin(a), 1.6]))
    return (torch.tensor(np.stack(Ks), dtype=torch.float32)[None],
            torch.tensor(np.stack(Ts), dtype=torch.float32)[None])


def run_case(case: dict) -> dict:
    """One case in this process: build, warm up, time, measure peak memory."""
    import resource

    import torch

    torch.set_num_threads(case["threads"])
    from tritool.model.autoencoder import TriplaneAutoencoder
    from tritool.model.autoencoder import parameter_counts
    from tritool.model.presets import get_preset

    dev = torch.device(case["device"])
    cuda = dev.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)

    def rss_mb() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB

    a = torch.randn(1024, 1024, device=dev)

    def matmul_baseline() -> float:
        """Seconds per 1024^3 matmul, timed next to every forward (the machine's speed right then)."""
        a @ a
        sync()
        t = time.perf_counter()
        for _ in range(5):
            a @ a
        sync()
        return (time.perf_counter() - t) / 5

    cfg = get_preset(case["preset"], [f"lifting.variant={case['variant']}", *case.get("overrides", [])])
    hw = tuple(case["hw"]) if case.get("hw") else tuple(cfg.image_hw)
    torch.manual_seed(0)
    model = TriplaneAutoencoder(cfg, with_renderer=False).eval().to(dev)
    counts = parameter_counts(model)
    K, T = make_rig(case["cameras"], hw)
    K, T = K.to(dev), T.to(dev)
    images = torch.rand(1, case["cameras"], 3, *hw, device=dev)
    rss_build = rss_mb()
    if cuda:
        torch.cuda.reset_peak_memory_stats()

    enc_s, lift_s, tot_s, mm_s = [], [], [], []
    with torch.inference_mode():
        for i in range(1 + case["repeats"]):
            mm = matmul_baseline()
            sync()
            t0 = time.perf_counter()
            feats = model.image_features(images)
            sync()
            t1 = time.perf_counter()
            planes = model.lifting(feats, K, T, hw)
            sync()
            t2 = time.perf_counter()
            if i:  # the first run is the warm-up
                enc_s.append(t1 - t0)
                lift_s.append(t2 - t1)
                tot_s.append(t2 - t0)
                mm_s.append(mm)
            del feats, planes
    out = dict(case)
    out.update(
        hw=list(hw),
        grid=list(cfg.grid_spec().shape),
        feat_dim=cfg.feat_dim,
        encoder=cfg.encoder.backbone,
        queries=model.lifting.num_queries,
        query_chunk=cfg.lifting.query_chunk,
        params={k: counts[k] for k in ("encoder", "lifting")},
        encoder_s=statistics.median(enc_s),
        lifting_s=statistics.median(lift_s),
        forward_s=statistics.median(tot_s),
        forward_min_s=min(tot_s),  # least disturbed by other processes on a shared machine
        forward_all_s=tot_s,
        matmul_1024_s=statistics.median(mm_s),
        ratio_to_matmul=statistics.median(t / m for t, m in zip(tot_s, mm_s)),
        rss_after_build_mb=rss_build,
        loadavg_1min_at_end=os.getloadavg()[0],  # > threads means other processes shared the cores
    )
    if cuda:
        out["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
        out["device_name"] = torch.cuda.get_device_name()
    out["peak_rss_mb"] = rss_mb()
    return out



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--preset", choices=["cpu-small", "paper"], action="append",
                    help="repeatable; default: cpu-small and paper (only cpu-small with --quick)")
    ap.add_argument("--variant", choices=["grid", "pillar"], action="append", help="repeatable; default both")
    ap.add_argument("--quick", action="store_true", help="CI size: cpu-small, 1 timed repeat")
    ap.add_argument("--cameras", type=int, default=7)
    ap.add_argument("--hw", type=int, nargs=2, default=None, help="image H W (default: the preset's)")
    ap.add_argument("--repeats", type=int, default=None, help="timed runs after the warm-up (default 3, quick 1)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--override", action="append", default=[], help="a.b=value, applied to every case")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per case")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        print(json.dumps(run_case(json.loads(args.worker))))
        return 0
    if args.out is None:
        ap.error("--out is required")

    presets = args.preset or (["cpu-small"] if args.quick else ["cpu-small", "paper"])
    variants = args.variant or ["pillar", "grid"]
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 3)
    results, failures = [], []
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for preset in presets:
        for variant in variants:
            case = dict(preset=preset, variant=variant, cameras=args.cameras, hw=args.hw, repeats=repeats,
                        threads=args.threads, device=args.device, overrides=args.override)
            r, error = run_case_subprocess(__file__, case, env, args.timeout)
            if error:
                failures.append(dict(case, error=error))
                print(f"{preset:9s} {variant:6s}", "failed:", error, file=sys.stderr)
                continue
            results.append(r)
            mem = f"peak {r['peak_rss_mb']:.0f} MB (after build {r['rss_after_build_mb']:.0f})"
            if "peak_cuda_mb" in r:
                mem = f"cuda peak {r['peak_cuda_mb']:.0f} MB"
            print(f"{preset:9s} {variant:6s} {r['cameras']} x {r['hw'][0]}x{r['hw'][1]}  queries {r['queries']:>7d}  "
                  f"forward {r['forward_s']:.3f} s (min {r['forward_min_s']:.3f}; enc {r['encoder_s']:.3f}, lift {r['lifting_s']:.3f})  "
                  f"{mem}  "
                  f"lifting params {r['params']['lifting']:,}", file=sys.stderr)
    summary = {}
    for preset in presets:
        by = {r["variant"]: r for r in results if r["preset"] == preset}
        if "grid" in by and "pillar" in by:
            summary[f"{preset}_grid_over_pillar_lifting_time"] = by["grid"]["lifting_s"] / by["pillar"]["lifting_s"]
    report = dict(
        benchmark="lifting",
        machine=dict(platform=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(),
                     threads=args.threads, loadavg_at_end=os.getloadavg()),
        reference=PAPER_REFERENCE,
        results=results,
        failures=failures,
        summary=summary,
    )
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    tmp.replace(args.out)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
