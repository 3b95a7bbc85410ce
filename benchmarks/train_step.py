"""One `fit --preset paper` training step, timed and measured part by part (issue 16 item 4).

    python benchmarks/train_step.py --out r.json                    # paper, 4 and 7 cameras, 320x512, CPU
    python benchmarks/train_step.py --cams 7 --checkpoint none,all --out c.json
    python benchmarks/train_step.py --device cuda --out g.json      # bf16 autocast, as fit does on CUDA
    python benchmarks/train_step.py --quick --out q.json            # CI size (tests/test_benchmarks.py)

What runs is fit's step, from fit's own pieces: `get_fit_preset("paper")` (96x96x48 grid, D_f 192,
DINOv2-small built from scratch: no download, 320x512, 8192 L1 rays + 4 LPIPS patches of 32x32), the
model `build_model` makes, `select_rays` (model/render/rays.py) and `_loss` (engine/train.py), AdamW with fit's
clipping, and on CUDA fit's bf16 autocast around the model. The model call is split into its three
parts exactly as `TriplaneAutoencoder.forward` composes them (encoder -> lifting -> renderer), each
timed on its own, then the loss (L1 + LPIPS: LPIPS dominates it), backward and the optimizer step.
The images are random (the cost does not depend on their content; which grid cells each camera sees
does, and comes from the 7-camera rig of benchmarks/lifting.py). LPIPS uses the offline AlexNet
weights when they are installed (`make weights`) and otherwise the same network with a random trunk
(same cost, recorded as `lpips_weights`).

Backward is split by gradient hooks (`backward_split_s`): until the rendered colours' gradient exists
(LPIPS + L1), then until the three planes' (renderer), the image features' (lifting), the end (encoder).

Times: wall seconds per part (`parts_s`) and the process CPU seconds of each part (`parts_cpu_s`, all
threads together: on a shared machine the CPU seconds stay meaningful when wall time does not).

Memory: every case runs in its own process. CPU: peak RSS (ru_maxrss, includes the runtime and the
weights: `rss_after_build_mb`) and, per part, the highest RSS a 5 ms sampling thread saw while that
part ran (`part_peak_rss_mb`; the forward parts' RSS climbs as activations are saved for backward).
CUDA: torch.cuda.max_memory_allocated over the step and per part.

Checkpointing variants (--checkpoint, comma-separated): `all` (the paper preset: lifting and renderer
recompute in backward), `none`, `lifting` (lifting only), `render` (renderer only), `all+encoder`
(plus the ViT's blocks, encoder.checkpoint). The summary gives each variant's step time and peak over
`all` (the cost and saving of checkpointing, measured in the same run), the 7-camera target
(<= 5 GB peak RSS on CPU), and the ratios to the public reimplementation's anchor (41.6 s and
13.2 GB for a comparable step at half this grid, 48x48x24). A 1024^3 matmul timed in each process is
the machine baseline (`ratio_to_matmul`), so numbers from busy or different machines compare.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import threading
import time
from pathlib import Path

from tritool.bench.harness import matmul_s as harness_matmul_s
from tritool.bench.harness import peak_rss_mb, run_case_subprocess

ROOT = Path(__file__).resolve().parents[1]
ANCHOR = {"public_reimplementation_half_grid": {"grid": [48, 48, 24], "step_s": 41.6, "peak_gb": 13.2,
                                                "full_grid_peak_gb_by_saved_activations": 50.0}}
TARGETS = {"cams_7_peak_rss_gb_cpu": 5.0}
CHECKPOINT_VARIANTS = {
    "all": ["lifting.checkpoint=true", "render.checkpoint=true"],
    "none": ["lifting.checkpoint=false", "render.checkpoint=false"],
    "lifting": ["lifting.checkpoint=true", "render.checkpoint=false"],
    "render": ["lifting.checkpoint=false", "render.checkpoint=true"],
    "all+encoder": ["lifting.checkpoint=true", "render.checkpoint=true", "encoder.checkpoint=true"],
}
# CI size: the paper preset's pieces (DINOv2-small, pillar lifting, LPIPS) on a tiny grid and images.
QUICK_OVERRIDES = ["grid.sx=16", "grid.sy=16", "grid.sz=8", "image_hw=[56,84]", "train.rays_per_step=256",
                   "train.lpips_patches=1"]
PARTS = ("select_rays", "encoder", "lifting", "render", "loss", "backward", "optimizer")


class RssSampler:
    """Highest resident set size seen per phase, sampled every `interval` s from /proc/self/statm."""

    def __init__(self, interval: float = 0.005):
        self.interval = interval
        self.page = os.sysconf("SC_PAGE_SIZE")
        self.phase: str | None = None
        self.peaks: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def rss_mb(self) -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self.page / 2**20

    def _run(self):
        while not self._stop.is_set():
            phase = self.phase
            if phase is not None:
                rss = self.rss_mb()
                if rss > self.peaks.get(phase, 0.0):
                    self.peaks[phase] = rss
            time.sleep(self.interval)

    def start(self):
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        self._thread.join()


def backward_marks(rgb, planes, feats, sync) -> dict[str, list[float]]:
    """Hooks that note when backward has produced the gradient of the rendered colours (LPIPS and L1 done),
    of each plane (renderer done) and of the image features (lifting done); the rest is the encoder."""
    marks: dict[str, list[float]] = {"rgb": [], "planes": [], "feats": []}

    def mark(name):
        def hook(grad):
            sync()
            marks[name].append(time.perf_counter())
        return hook

    rgb.register_hook(mark("rgb"))
    for p in planes:
        p.register_hook(mark("planes"))
    feats.register_hook(mark("feats"))
    return marks


def split_backward(t0: float, marks: dict[str, list[float]], t_end: float) -> dict[str, float | None]:
    """Backward seconds per part from `backward_marks` (None when a mark is missing)."""
    if not (marks["rgb"] and len(marks["planes"]) == 3 and marks["feats"]):
        return {"loss": None, "render": None, "lifting": None, "encoder": None}
    t_rgb, t_planes, t_feats = marks["rgb"][0], max(marks["planes"]), marks["feats"][0]
    return {"loss": t_rgb - t0, "render": t_planes - t_rgb, "lifting": t_feats - t_planes, "encoder": t_end - t_feats}


def run_case(case: dict) -> dict:
    """One case in this process: build fit's model and loss, run warm-up + timed steps part by part."""

    import torch

    torch.set_num_threads(case["threads"])
    dev = torch.device(case["device"])
    cuda = dev.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)

    from lifting import make_rig  # the shared 7-camera rig (benchmarks/lifting.py)

    from tritool.engine.config import get_fit_preset, override_fit
    from tritool.engine.train import _loss, build_model, step_generator
    from tritool.model.render.rays import select_rays
    from tritool.errors import TritoolError
    from tritool.model.losses import ReconstructionLoss
    from tritool.model.autoencoder import parameter_counts

    matmul_s = harness_matmul_s(dev)

    cfg = override_fit(get_fit_preset("paper"), case["overrides"])
    cfg.train.cams = str(case["cams"])
    tc = cfg.train
    H, W = cfg.model.image_hw
    torch.manual_seed(tc.seed)
    model = build_model(cfg).to(dev).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    lambda_lpips = tc.lambda_lpips if tc.lpips_patches else 0.0
    try:
        loss_fn = ReconstructionLoss(lambda_lpips=lambda_lpips, lambda_l1=tc.lambda_l1, lambda_depth=0.0)
        lpips_weights = "alexnet (offline weights)" if lambda_lpips else "off"
    except TritoolError:
        loss_fn = ReconstructionLoss(lambda_lpips=lambda_lpips, lambda_l1=tc.lambda_l1, lambda_depth=0.0,
                                     lpips_random_trunk=True)
        lpips_weights = "random trunk (weights not installed; same cost)"
    loss_fn = loss_fn.to(dev)

    N = case["cams"]
    K, T = make_rig(N, (H, W))
    g0 = torch.Generator().manual_seed(0)
    batch = {"images": torch.rand(1, N, 3, H, W, generator=g0).to(dev), "K": K.to(dev), "T_ego_cam": T.to(dev)}
    sync()
    rss_build = peak_rss_mb()
    sampler = RssSampler().start() if not cuda else None

    def phase(name: str):
        sync()
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        elif sampler is not None:
            sampler.phase = name
        cpu_start[name] = time.process_time()
        return time.perf_counter()

    cpu_start: dict[str, float] = {}

    cuda_peaks: dict[str, float] = {}
    steps = []
    for i in range(1 + case["repeats"]):  # the first step is the warm-up
        times, cpu_times = {}, {}
        c0 = time.process_time()
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        step_cuda_peak = 0.0

        def done(name: str, t0: float):
            nonlocal step_cuda_peak
            sync()
            times[name] = time.perf_counter() - t0
            cpu_times[name] = time.process_time() - cpu_start[name]
            if cuda:
                peak = torch.cuda.max_memory_allocated() / 2**20
                cuda_peaks[name] = max(cuda_peaks.get(name, 0.0), peak)
                step_cuda_peak = max(step_cuda_peak, peak)

        t0 = phase("select_rays")
        g = step_generator(tc.seed, i, 0)
        origins, dirs, target, target_depth, n_rand = select_rays(
            batch, tc.rays_per_step, tc.lpips_patches, tc.patch_size, tc.patch_stride, g)
        origins, dirs = origins.to(dev), dirs.to(dev)
        done("select_rays", t0)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda):  # fit's autocast
            t0 = phase("encoder")
            feats = model.image_features(batch["images"])
            done("encoder", t0)
            t0 = phase("lifting")
            planes = model.lifting(feats, batch["K"], batch["T_ego_cam"], image_hw=(H, W))
            done("lifting", t0)
            t0 = phase("render")
            out = model.render(planes, origins, dirs)
            done("render", t0)
        t0 = phase("loss")
        loss, parts = _loss(loss_fn, out, target, target_depth, n_rand, tc)
        done("loss", t0)
        t0 = phase("backward")
        optimizer.zero_grad(set_to_none=True)
        marks = backward_marks(out["rgb"], planes, feats, sync)
        loss.backward()
        done("backward", t0)
        times["backward_split"] = split_backward(t0, marks, t0 + times["backward"])
        t0 = phase("optimizer")
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        optimizer.step()
        done("optimizer", t0)
        if sampler is not None:
            sampler.phase = None
        times["step"] = sum(times[p] for p in PARTS)
        times["cpu"] = time.process_time() - c0
        if i:
            steps.append(dict(times, cpu_parts=cpu_times, loss=float(loss.detach()), lpips=float(parts["lpips"]), grad_norm=float(gnorm),
                              **({"cuda_peak_mb": step_cuda_peak} if cuda else {})))
        del out, loss, planes, feats
    if sampler is not None:
        sampler.stop()

    def med(key):
        return statistics.median(s[key] for s in steps)

    step_s = med("step")
    res = dict(case)
    res.update(
        grid=list(cfg.model.grid_spec().shape), feat_dim=cfg.model.feat_dim, image_hw=[H, W],
        encoder=cfg.model.encoder.backbone, lifting_variant=cfg.model.lifting.variant,
        rays=tc.rays_per_step, lpips_patches=tc.lpips_patches, patch_size=tc.patch_size,
        samples_per_ray=cfg.model.render.n_samples + cfg.model.render.n_importance,
        checkpointing={"lifting": cfg.model.lifting.checkpoint, "render": cfg.model.render.checkpoint,
                       "encoder": cfg.model.encoder.checkpoint},
        lpips_weights=lpips_weights, params=parameter_counts(model),
        step_s=step_s, parts_s={p: med(p) for p in PARTS}, cpu_s=med("cpu"),
        parts_cpu_s={p: statistics.median(s["cpu_parts"][p] for s in steps) for p in PARTS},
        backward_split_s={k: (statistics.median(s["backward_split"][k] for s in steps)
                              if all(s["backward_split"][k] is not None for s in steps) else None)
                          for k in ("loss", "render", "lifting", "encoder")},
        part_share={p: med(p) / step_s for p in PARTS}, steps=steps,
        matmul_1024_s=matmul_s, ratio_to_matmul=step_s / matmul_s,
        rss_after_build_mb=rss_build, peak_rss_mb=peak_rss_mb(),
        grads_finite=all(bool(torch.isfinite(p.grad).all()) for p in model.parameters() if p.grad is not None),
    )
    if sampler is not None:
        res["part_peak_rss_mb"] = {p: sampler.peaks.get(p) for p in PARTS}
    if cuda:
        res["peak_cuda_mb"] = max(s["cuda_peak_mb"] for s in steps)
        res["part_peak_cuda_mb"] = cuda_peaks
        res["device_name"] = torch.cuda.get_device_name()
    return res


def summarise(results: list[dict], device: str) -> dict:
    out: dict = {}
    anchor = ANCHOR["public_reimplementation_half_grid"]
    for r in results:
        key = f"cams_{r['cams']}_{r['variant']}"
        peak_gb = (r["peak_cuda_mb"] if "peak_cuda_mb" in r else r["peak_rss_mb"]) / 1024
        top = max(r["parts_s"], key=r["parts_s"].get)
        out[key] = {"step_s": r["step_s"], "peak_gb": peak_gb, "dominant_part": top,
                    "dominant_share": r["part_share"][top],
                    "step_over_anchor": r["step_s"] / anchor["step_s"], "peak_over_anchor": peak_gb / anchor["peak_gb"]}
        base = next((b for b in results if b["cams"] == r["cams"] and b["variant"] == "all"), None)
        if base is not None and base is not r:
            base_peak = (base["peak_cuda_mb"] if "peak_cuda_mb" in base else base["peak_rss_mb"]) / 1024
            out[key]["step_over_all"] = r["step_s"] / base["step_s"]
            out[key]["peak_over_all"] = peak_gb / base_peak
        if r["cams"] == 7 and device == "cpu" and r["variant"] == "all":
            out["cams_7_meets_peak_target"] = peak_gb <= TARGETS["cams_7_peak_rss_gb_cpu"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--cams", default=None, help="comma-separated camera counts (default 4,7; quick 2)")
    ap.add_argument("--checkpoint", default=None,
                    help=f"comma-separated variants of {sorted(CHECKPOINT_VARIANTS)} (default: all; 7 cams also none)")
    ap.add_argument("--quick", action="store_true", help="CI size: tiny grid and images, 2 cameras, 1 timed step")
    ap.add_argument("--repeats", type=int, default=None, help="timed steps after the warm-up (default 2, quick 1)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="fit override for every case (as `fit --set`), e.g. train.rays_per_step=4096")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per case")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        print(json.dumps(run_case(json.loads(args.worker))))
        return 0
    if args.out is None:
        ap.error("--out is required")

    cams = [int(c) for c in (args.cams or ("2" if args.quick else "4,7")).split(",")]
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 2)
    base = (QUICK_OVERRIDES if args.quick else []) + list(args.set)
    cases = []
    for n in cams:
        variants = args.checkpoint.split(",") if args.checkpoint else (["all", "none"] if n == 7 and not args.quick
                                                                         else ["all"])
        for v in variants:
            if v not in CHECKPOINT_VARIANTS:
                ap.error(f"--checkpoint {v!r}: choose from {sorted(CHECKPOINT_VARIANTS)}")
            cases.append(dict(cams=n, variant=v, overrides=base + CHECKPOINT_VARIANTS[v], repeats=repeats,
                              threads=args.threads, device=args.device, quick=args.quick))
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    load_start = os.getloadavg()
    results, failures = [], []
    for case in cases:
        r, error = run_case_subprocess(__file__, case, env, args.timeout)
        label = f"{case['cams']} cams, checkpoint {case['variant']:11s}"
        if error:
            failures.append(dict(case, error=error))
            print(label, "failed:", error, file=sys.stderr)
            continue
        results.append(r)
        ps = r["parts_s"]
        mem = (f"cuda peak {r['peak_cuda_mb'] / 1024:.2f} GB" if "peak_cuda_mb" in r
               else f"peak RSS {r['peak_rss_mb'] / 1024:.2f} GB (after build {r['rss_after_build_mb'] / 1024:.2f})")
        print(f"{label} step {r['step_s']:.2f} s = encoder {ps['encoder']:.2f} + lifting {ps['lifting']:.2f} + "
              f"render {ps['render']:.2f} + loss/LPIPS {ps['loss']:.2f} + backward {ps['backward']:.2f} + "
              f"optimizer {ps['optimizer']:.2f} (+ rays {ps['select_rays']:.2f}); {mem}; "
              f"{r['ratio_to_matmul']:.0f}x matmul", file=sys.stderr)
    import torch

    report = dict(
        benchmark="train_step", anchor=ANCHOR, targets=TARGETS, summary=summarise(results, args.device),
        results=results, failures=failures,
        machine=dict(platform=platform.platform(), python=platform.python_version(), cpus=os.cpu_count(),
                     threads=args.threads, torch=torch.__version__, load_avg_at_start=load_start,
                     load_avg_at_end=os.getloadavg()),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    from tritool.atomic import write_json_atomic

    write_json_atomic(args.out, report)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
