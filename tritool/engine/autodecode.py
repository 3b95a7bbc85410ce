"""Auto-decoding: the three planes of every frame optimised directly, with one renderer (decoder and
background) trained from scratch with them and shared by the frames. No image encoder, no lifting: what this
grid, D_f and renderer can represent at all, the ceiling of the capacity ladder (`tritool bench capacity`,
stage a). A bounded run gives a lower bound of that ceiling; its convergence curve says how far from
converged it stopped.

Everything but the planes is fit's: the model preset's renderer, `select_rays` over the frames' cameras, the
same loss (`train._loss`: L1 on random rays, LPIPS on patches when the preset has them), AdamW with fit's
warm-up + cosine (`lr_at`) and the same seeding per step (`step_generator`), so stage (a) and the autoencoder
of stage (b) differ only in where the planes come from.

frames: `frame_inputs` items (images (N, 3, H, W) in [0, 1], K (N, 3, 3) for H x W, T_ego_cam (N, 4, 4));
every frame must have the same cameras and size (one rig).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from tritool.engine.config import FitConfig
from tritool.model.triplane import PLANE_AXES, Triplane


@dataclass
class AutodecodeConfig:
    steps: int = 2000
    lr_planes: float = 1e-1  # the planes' peak lr (the renderer uses fit's train.lr); same warm-up + cosine
    init_std: float = 0.1  # planes start at 1 + init_std * N(0, 1): their product starts near 1 (lifting's out_bias)
    eval_every: int = 100  # full-image PSNR of every frame at the training size every this many steps
    time_budget_s: float | None = None  # training-step seconds (the curve's renders not counted): fixes the step
    # count after the warm-up to what fits, as fit does, and stops there at the latest
    seed: int = 0


class FramePlanes(nn.Module):
    """One learnable Triplane per frame: xy (F, D, Sx, Sy), xz (F, D, Sx, Sz), yz (F, D, Sy, Sz)."""

    def __init__(self, n_frames: int, feat_dim: int, shape_xyz: tuple[int, int, int], init_std: float,
                 generator: torch.Generator | None = None):
        super().__init__()
        planes = []
        for r, c in PLANE_AXES:
            noise = torch.randn(n_frames, feat_dim, shape_xyz[r], shape_xyz[c], generator=generator)
            planes.append(nn.Parameter(1.0 + init_std * noise))
        self.xy, self.xz, self.yz = planes

    def forward(self, idx: torch.Tensor | list[int]) -> Triplane:
        idx = torch.as_tensor(idx, dtype=torch.long, device=self.xy.device)
        return Triplane(self.xy[idx], self.xz[idx], self.yz[idx])

    @property
    def floats_per_frame(self) -> int:
        return sum(p[0].numel() for p in (self.xy, self.xz, self.yz))


@dataclass
class AutodecodeResult:
    planes: FramePlanes
    renderer: nn.Module
    curve: list[dict]  # {step, seconds, cpu_s, psnr (full images, training size), train_psnr (random rays)}
    steps: int
    seconds: float
    cpu_seconds: float  # process CPU time of the steps (all threads), evaluation excluded

    @property
    def cpu_s_per_step(self) -> float:
        return self.cpu_seconds / max(1, self.steps)


def render_frames(renderer, planes: Triplane, frames: list[dict], hw: tuple[int, int] | None = None,
                  key: str | None = None, chunk: int = 16384) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every camera of every frame, planes (F, ...) in frame order, under no_grad in eval mode.

    hw / key: render at frames[i]["extra"][key]'s K and size instead of the training one.
    -> rgb (F, N, 3, H, W) clamped to [0, 1], depth (F, N, H, W), opacity (F, N, H, W)."""
    was = renderer.training
    renderer.eval()
    rgbs, depths, ops = [], [], []
    try:
        with torch.no_grad():
            for i, f in enumerate(frames):
                view = f if key is None else f["extra"][key]
                H, W = view["images"].shape[-2:] if hw is None else hw
                one = Triplane(*(p[i : i + 1] for p in planes))
                rgb, depth, op = renderer.render_image(one, view["K"][None], f["T_ego_cam"][None], H, W, chunk=chunk)
                rgbs.append(rgb[0].clamp(0, 1))
                depths.append(depth[0])
                ops.append(op[0])
    finally:
        renderer.train(was)
    return torch.stack(rgbs), torch.stack(depths), torch.stack(ops)


def image_psnr(pred: torch.Tensor, gt: torch.Tensor) -> float:
    """Mean over images (..., 3, H, W) of 10 log10(1 / MSE) (SPEC §6: per image, then averaged)."""
    mse = ((pred.double() - gt.double()) ** 2).flatten(-3).mean(-1).flatten()
    return float(torch.mean(-10.0 * torch.log10(mse.clamp_min(1e-20))))


def autodecode(frames: list[dict], cfg: FitConfig, ad: AutodecodeConfig,
               on_step: Callable[[dict], None] | None = None, clock: Callable[[], float] = time.perf_counter
               ) -> AutodecodeResult:
    """Fit FramePlanes + a fresh renderer of cfg.model to `frames` (see the module docstring)."""
    from tritool.engine.train import BUDGET_PROBE_STEPS, DistInfo, StepBatchSampler, planned_steps
    from tritool.model.losses import ReconstructionLoss
    from tritool.model.render import Renderer

    if not frames:
        raise ValueError("autodecode needs at least one frame")
    shapes = {tuple(f["images"].shape) for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"every frame needs the same cameras and size, got {sorted(shapes)}")
    tc = dataclasses.replace(cfg.train, steps=int(ad.steps))
    mc = cfg.model
    torch.manual_seed(ad.seed)
    grid = mc.grid_spec()
    renderer = Renderer(mc.render, grid, mc.feat_dim)
    planes = FramePlanes(len(frames), mc.feat_dim, grid.shape, ad.init_std,
                         torch.Generator().manual_seed(ad.seed))
    optimizer = torch.optim.AdamW([
        {"params": list(renderer.parameters()), "lr": tc.lr, "weight_decay": tc.weight_decay, "base": tc.lr},
        {"params": list(planes.parameters()), "lr": ad.lr_planes, "weight_decay": 0.0, "base": ad.lr_planes},
    ])
    loss_fn = ReconstructionLoss(lambda_lpips=tc.lambda_lpips if tc.lpips_patches else 0.0,
                                 lambda_l1=tc.lambda_l1, lambda_depth=0.0)
    images = torch.stack([f["images"] for f in frames])
    Ks = torch.stack([f["K"] for f in frames])
    Ts = torch.stack([f["T_ego_cam"] for f in frames])
    per_step = min(tc.frames_per_step, len(frames))
    sampler = StepBatchSampler(len(frames), per_step, ad.seed, 0, tc.steps, DistInfo())

    curve: list[dict] = []
    t_run, cpu_steps, cpu_mark = 0.0, 0.0, time.process_time()
    t_mark = clock()

    def evaluate(step: int, train_psnr: float | None):
        nonlocal cpu_mark, t_mark, t_run, cpu_steps
        cpu_steps += time.process_time() - cpu_mark
        t_run += clock() - t_mark
        rgb, _, _ = render_frames(renderer, planes(list(range(len(frames)))), frames)
        point = {"step": step, "seconds": t_run, "cpu_s": cpu_steps, "psnr": image_psnr(rgb, images),
                 "train_psnr": train_psnr}
        curve.append(point)
        if on_step:
            on_step(point)
        cpu_mark, t_mark = time.process_time(), clock()

    evaluate(0, None)
    step, recent = 0, []
    speed_from = None
    renderer.train()
    while step < tc.steps:
        idx = sampler.indices_for_step(step)
        batch = {"images": images[idx], "K": Ks[idx], "T_ego_cam": Ts[idx]}
        psnr = _train_step(renderer, planes, optimizer, loss_fn, batch, idx, tc, ad.seed, step)
        step += 1
        recent = (recent + [psnr])[-20:]
        if ad.time_budget_s:
            elapsed = t_run + clock() - t_mark
            if step == max(1, BUDGET_PROBE_STEPS // 2):
                speed_from = (step, elapsed)
            if step == max(tc.warmup_steps, BUDGET_PROBE_STEPS) and speed_from is not None:
                sec = (elapsed - speed_from[1]) / max(1, step - speed_from[0])
                tc = dataclasses.replace(tc, steps=planned_steps(step, elapsed, ad.time_budget_s, sec, tc.steps))
            if elapsed >= ad.time_budget_s:
                tc = dataclasses.replace(tc, steps=step)
        if step % ad.eval_every == 0 or step == tc.steps:
            evaluate(step, float(np.mean(recent)))
    return AutodecodeResult(planes=planes, renderer=renderer, curve=curve, steps=step, seconds=t_run,
                            cpu_seconds=cpu_steps)


def _train_step(renderer, planes, optimizer, loss_fn, batch: dict, idx: list[int], tc, seed: int, step: int) -> float:
    """One step of fit's kind on the planes of frames `idx` and the renderer; its training-ray PSNR."""
    from tritool.engine.train import _loss, lr_at, step_generator
    from tritool.model.render.rays import select_rays

    g = step_generator(seed, step, 0)
    torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=g)))
    origins, dirs, target, _, n_rand = select_rays(batch, tc.rays_per_step, tc.lpips_patches, tc.patch_size,
                                                    tc.patch_stride, g)
    factor = lr_at(step, tc) / tc.lr
    for group in optimizer.param_groups:
        group["lr"] = group["base"] * factor
    out = renderer(planes(idx), origins, dirs)
    loss, _ = _loss(loss_fn, out, target, None, n_rand, tc)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(renderer.parameters(), tc.grad_clip)
    optimizer.step()
    with torch.no_grad():
        mse = torch.mean((out["rgb"][:, :n_rand] - target[:, :n_rand]) ** 2)
    return float(-10 * torch.log10(mse.clamp_min(1e-10)))


def converged_note(curve: list[dict], last_fraction: float = 0.2) -> dict:
    """How far from converged a bounded run stopped: the PSNR gained over its last `last_fraction` of steps."""
    if len(curve) < 2:
        return {"gain_db_last": math.nan, "over_steps": 0}
    end = curve[-1]
    cut = end["step"] * (1.0 - last_fraction)
    start = max((p for p in curve if p["step"] <= cut), key=lambda p: p["step"], default=curve[0])
    return {"gain_db_last": end["psnr"] - start["psnr"], "over_steps": end["step"] - start["step"]}
