"""Renderer training-step benchmark: rays -> render -> L1 + depth loss -> backward into the planes.

    python benchmarks/render.py --out r.json            # paper and cpu-small, both plane samplers
    python benchmarks/render.py --quick --out q.json    # CI size: cpu-small only, 1 timed repeat

Cases (SPEC §4; sizes from the issue):
  paper      20,480 rays x 64 samples against 96x96x48 planes, D_f = 192 (GridSpec.paper())
  cpu-small   2,048 rays x 32 samples against 32x32x16 planes, D_f = 32 (GridSpec.scaled(32, 32, 16))
each with plane_sampler "gather" (embedding_bag, the default) and "grid_sample" (sample_triplane, the baseline).

Every case runs in its own subprocess so its peak memory is its own: ru_maxrss of that process (includes
the Python/torch runtime, reported separately as `rss_after_build_mb`). Times are medians of `--repeats`
steps after one warm-up, split into forward and backward; `cpu_s` is the process CPU time of a step (less
sensitive to other jobs on a shared machine than wall time). A fixed 1024^3 matmul timed in the same
process is the baseline (`ratio_to_matmul`), and `summary` gives each sampler's time over grid_sample's.
Rays: 7 cameras around the ego (the lifting benchmark's rig) at 320x512, random pixels.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

from tritool.bench.harness import matmul_s as harness_matmul_s
from tritool.bench.harness import peak_rss_mb, run_case_subprocess
from tritool.model.presets import parse_value

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

CASES = {
    "paper": dict(grid="paper", feat_dim=192, rays=20480, samples=64),
    "cpu-small": dict(grid=(32, 32, 16), feat_dim=32, rays=2048, samples=32),
}
TARGETS = {
    "paper_step_s_2_threads": 12.0,
    "paper_peak_gb": 4.0,
    "public_reimplementation": {"step_s": 23.8, "peak_gb": 6.6},
}


def make_rays(n_rays: int, seed: int = 0):
    """(1, n_rays, 3) origins and dirs from a 7-camera rig at 320x512, uniformly random pixels."""
    import torch
    from lifting import make_rig  # the shared rig (benchmarks/lifting.py)

    from tritool.model.render.rays import camera_rays, sample_random_pixels

    H, W = 320, 512
    K, T = make_rig(7, (H, W))  # (1, 7, 3, 3), (1, 7, 4, 4)
    g = torch.Generator().manual_seed(seed)
    cam = torch.randint(0, 7, (n_rays,), generator=g)
    uv = sample_random_pixels(H, W, n_rays, generator=g)
    o, d = camera_rays(K[0, cam], T[0, cam], uv[:, None, :])
    return o[:, 0][None].contiguous(), d[:, 0][None].contiguous()


def run_case(case: dict) -> dict:

    import torch

    torch.set_num_threads(case["threads"])
    dev = torch.device(case.get("device", "cpu"))
    cuda = dev.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    from tritool.geometry.grid import GridSpec
    from tritool.model.render import RenderConfig, Renderer
    from tritool.model.triplane import Triplane

    matmul_s = harness_matmul_s(dev)

    spec = CASES[case["size"]]
    grid = GridSpec.paper() if spec["grid"] == "paper" else GridSpec.scaled(*spec["grid"])
    D = spec["feat_dim"]
    sx, sy, sz = grid.shape
    torch.manual_seed(0)
    # planes around 1 so their product is O(1), as an encoder's normalised output would be
    leaves = [torch.randn(1, D, a, b, device=dev).mul_(0.3).add_(1.0).requires_grad_()
              for a, b in ((sx, sy), (sx, sz), (sy, sz))]
    planes = Triplane(*leaves)
    cfg = RenderConfig(n_samples=spec["samples"], plane_sampler=case["sampler"], **case.get("render", {}))
    renderer = Renderer(cfg, grid, D).train().to(dev)
    origins, dirs = (x.to(dev) for x in make_rays(spec["rays"]))
    target_rgb = torch.rand(1, spec["rays"], 3, device=dev)
    target_depth = torch.rand(1, spec["rays"], device=dev) * 50
    rss_build = peak_rss_mb()
    if cuda:
        torch.cuda.reset_peak_memory_stats()

    fwd, bwd, tot, cpu = [], [], [], []
    for i in range(1 + case["repeats"]):
        for p in [*leaves, *renderer.parameters()]:
            p.grad = None
        sync()
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = renderer(planes, origins, dirs)
        loss = (out["rgb"] - target_rgb).abs().mean() + 0.01 * (out["depth"] - target_depth).abs().mean()
        sync()
        t1 = time.perf_counter()
        loss.backward()
        sync()
        t2 = time.perf_counter()
        c1 = time.process_time()
        if i:  # the first step is the warm-up
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
            tot.append(t2 - t0)
            cpu.append(c1 - c0)
        del out, loss
    step = statistics.median(tot)
    res = dict(case)
    res.update(
        grid=list(grid.shape), feat_dim=D, rays=spec["rays"], samples_per_ray=spec["samples"],
        render=dict(n_samples=cfg.n_samples, n_importance=cfg.n_importance, ray_chunk=cfg.ray_chunk,
                    point_chunk=cfg.point_chunk, checkpoint=cfg.checkpoint, plane_sampler=cfg.plane_sampler,
                    decoder=f"{cfg.decoder_layers}x{cfg.decoder_hidden}", background=cfg.background),
        forward_s=statistics.median(fwd), backward_s=statistics.median(bwd), step_s=step, step_all_s=tot,
        cpu_s=statistics.median(cpu), rays_per_s=spec["rays"] / step,
        matmul_1024_s=matmul_s, ratio_to_matmul=step / matmul_s,
        rss_after_build_mb=rss_build, peak_rss_mb=peak_rss_mb(),
        plane_grad_finite=all(bool(torch.isfinite(p.grad).all()) for p in leaves),
    )
    if cuda:
        res["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
        res["device_name"] = torch.cuda.get_device_name()
    return res



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--size", choices=sorted(CASES), action="append",
                    help="repeatable; default paper and cpu-small (cpu-small only with --quick)")
    ap.add_argument("--sampler", choices=["gather", "grid_sample"], action="append", help="repeatable; default both")
    ap.add_argument("--quick", action="store_true", help="CI size: cpu-small, 1 timed repeat")
    ap.add_argument("--repeats", type=int, default=None, help="timed steps after the warm-up (default 3, quick 1)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="RenderConfig override for every case, e.g. point_chunk=65536 or checkpoint=false")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per case")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        print(json.dumps(run_case(json.loads(args.worker))))
        return 0
    if args.out is None:
        ap.error("--out is required")

    render = {key: parse_value(value) for key, _, value in (item.partition("=") for item in args.set)}
    sizes = args.size or (["cpu-small"] if args.quick else ["cpu-small", "paper"])
    samplers = args.sampler or ["gather", "grid_sample"]
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 3)
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    results, failures = [], []
    for size in sizes:
        for sampler in samplers:
            case = dict(size=size, sampler=sampler, repeats=repeats, threads=args.threads, device=args.device,
                        render=render)
            r, error = run_case_subprocess(__file__, case, env, args.timeout)
            if error:
                failures.append(dict(case, error=error))
                print(f"{size:9s} {sampler:11s}", "failed:", error, file=sys.stderr)
                continue
            results.append(r)
            print(f"{size:9s} {sampler:11s} {r['rays']} rays x {r['samples_per_ray']}  step {r['step_s']:.2f} s "
                  f"(fwd {r['forward_s']:.2f}, bwd {r['backward_s']:.2f}, cpu {r['cpu_s']:.2f})  "
                  f"{r['rays_per_s']:,.0f} rays/s  peak {r['peak_rss_mb']:.0f} MB "
                  f"(after build {r['rss_after_build_mb']:.0f})"
                  + (f"  cuda peak {r['peak_cuda_mb']:.0f} MB" if "peak_cuda_mb" in r else ""), file=sys.stderr)
    summary = {}
    for size in sizes:
        by = {r["sampler"]: r for r in results if r["size"] == size}
        if "gather" in by and "grid_sample" in by:
            summary[f"{size}_gather_over_grid_sample_step"] = by["gather"]["step_s"] / by["grid_sample"]["step_s"]
        if size == "paper" and "gather" in by and args.device == "cpu":
            g = by["gather"]
            summary["paper_meets_targets"] = (g["step_s"] <= TARGETS["paper_step_s_2_threads"]
                                              and g["peak_rss_mb"] / 1024 <= TARGETS["paper_peak_gb"])
    report = dict(
        benchmark="render", targets=TARGETS, summary=summary, results=results, failures=failures,
        machine=dict(platform=platform.platform(), python=platform.python_version(), cpus=os.cpu_count(),
                     threads=args.threads, load_avg_at_start=os.getloadavg()),
    )
    import torch

    report["machine"]["torch"] = torch.__version__
    args.out.parent.mkdir(parents=True, exist_ok=True)
    from tritool.atomic import write_json_atomic

    write_json_atomic(args.out, report)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
