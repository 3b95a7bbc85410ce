"""`tritool fit`: train the triplane autoencoder from shards (CPU or GPU, one process or DDP via torchrun).

Determinism and exact resume: every source of randomness in a step (which frames, which rays and patches,
stratified jitter in the renderer) is seeded from (seed, step, rank), so a run resumed from a checkpoint
at step k replays steps k+1.. exactly as an uninterrupted run would (bit-for-bit on CPU).
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist

from tritool import __version__
from tritool.atomic import atomic_path, write_json_atomic
from tritool.data.dataset import FrameDataset
from tritool.engine.config import FitConfig, fit_config_from_dict, fit_config_to_dict
from tritool.errors import TritoolError

CONFIG = "config.json"
METRICS = "metrics.jsonl"
FINAL = "model.pt"
CKPT_DIR = "checkpoints"


# ------------------------------------------------------------------------------------------ distributed


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK; NCCL on CUDA, gloo on CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
    info = DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    if torch.cuda.is_available():
        torch.cuda.set_device(info.local_rank)
    return info


# ------------------------------------------------------------------------------------------ sampling


class StepBatchSampler(torch.utils.data.Sampler):
    """Frame indices for steps start..steps-1: epoch-wise permutations seeded by (seed, epoch), the global
    batch of each step split across ranks (a distributed sampler that can start at any step)."""

    def __init__(self, n_frames: int, per_rank: int, seed: int, start: int, steps: int, dist_info: DistInfo):
        self.n, self.per_rank, self.seed = n_frames, per_rank, seed
        self.start, self.steps, self.d = start, steps, dist_info

    def indices_for_step(self, step: int) -> list[int]:
        global_batch = self.per_rank * self.d.world
        out = []
        for j in range(self.per_rank):
            pos = step * global_batch + self.d.rank * self.per_rank + j
            epoch, k = divmod(pos, self.n)
            perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
            out.append(int(perm[k]))
        return out

    def __iter__(self):
        for step in range(self.start, self.steps):
            yield self.indices_for_step(step)

    def __len__(self):
        return max(0, self.steps - self.start)


def step_generator(seed: int, step: int, rank: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(np.random.default_rng([seed, step, rank, 7]).integers(2**62)))


def lr_at(step: int, cfg) -> float:
    """Linear warm-up then cosine decay to lr * min_lr_ratio."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


# ------------------------------------------------------------------------------------------ rays


def select_rays(batch: dict, n_rays: int, n_patches: int, patch: int, stride: int, g: torch.Generator):
    """Random rays (L1) and square patches (LPIPS) over all cameras of a batch of frames.

    Returns origins/dirs (B, R, 3), target rgb (B, R, 3), target depth (B, R) or None, and the number of
    leading rays that are random (the rest are n_patches * patch^2 patch pixels, patch-major, rows first).
    """
    from tritool.model.render.rays import camera_rays

    images, K, T = batch["images"], batch["K"], batch["T_ego_cam"]
    B, N, _, H, W = images.shape
    depth = batch.get("depth")
    cam_idx, uv = [], []
    # random rays: uniform over (camera, pixel)
    c = torch.randint(0, N, (B, n_rays), generator=g)
    u = torch.randint(0, W, (B, n_rays), generator=g)
    v = torch.randint(0, H, (B, n_rays), generator=g)
    cam_idx.append(c)
    uv.append(torch.stack([u, v], -1))
    if n_patches:
        span = stride * (patch - 1) + 1
        if span > H or span > W:
            raise TritoolError(f"LPIPS patch {patch}x{patch} (stride {stride}) does not fit {H}x{W} images; "
                               "lower train.patch_size")
        pc = torch.randint(0, N, (B, n_patches), generator=g)
        u0 = torch.randint(0, W - span + 1, (B, n_patches), generator=g)
        v0 = torch.randint(0, H - span + 1, (B, n_patches), generator=g)
        offs = torch.arange(patch) * stride
        pu = (u0[..., None, None] + offs[None, None, None, :]).expand(B, n_patches, patch, patch)
        pv = (v0[..., None, None] + offs[None, None, :, None]).expand(B, n_patches, patch, patch)
        cam_idx.append(pc[..., None, None].expand(B, n_patches, patch, patch).reshape(B, -1))
        uv.append(torch.stack([pu, pv], -1).reshape(B, -1, 2))
    cam_idx = torch.cat(cam_idx, 1)  # (B, R)
    uv = torch.cat(uv, 1)  # (B, R, 2) long
    bi = torch.arange(B)[:, None].expand_as(cam_idx)
    target = images[bi, cam_idx, :, uv[..., 1], uv[..., 0]]  # (B, R, 3)
    target_depth = depth[bi, cam_idx, uv[..., 1], uv[..., 0]] if depth is not None else None
    origins, dirs = camera_rays(K[bi, cam_idx], T[bi, cam_idx], uv.float()[..., None, :])
    return origins[..., 0, :], dirs[..., 0, :], target, target_depth, n_rays


# ------------------------------------------------------------------------------------------ checkpoints


def save_checkpoint(path: Path, model, optimizer, step: int, cfg: FitConfig, extra: dict | None = None) -> None:
    state = {
        "step": step,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "config": fit_config_to_dict(cfg),
        "tritool_version": __version__,
        **(extra or {}),
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises many types for a truncated/corrupt zip
        raise TritoolError(f"cannot read checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:120]})", path) from None
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise TritoolError("not a tritool checkpoint (no model/config)", path)
    return state


def checkpoints(run_dir: Path) -> list[Path]:
    return sorted((Path(run_dir) / CKPT_DIR).glob("step-*.pt"))


def build_model(cfg: FitConfig):
    from tritool.model.autoencoder import TriplaneAutoencoder

    return TriplaneAutoencoder(cfg.model)


def load_model(run_or_ckpt: str | Path, device: str = "cpu"):
    """A trained model from a run directory (model.pt, else the newest checkpoint) or a checkpoint file."""
    p = Path(run_or_ckpt)
    if p.is_dir():
        candidates = [p / FINAL] if (p / FINAL).exists() else checkpoints(p)[-1:]
        if not candidates:
            raise TritoolError("no model.pt or checkpoints/ in run directory", p)
        p = candidates[-1]
    elif not p.exists():
        raise TritoolError("no such run directory or checkpoint", p)
    state = load_checkpoint(p)
    cfg = fit_config_from_dict(state["config"])
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    return model.to(device).eval(), cfg, p


# ------------------------------------------------------------------------------------------ the loop


def fit(data: Path, run_dir: Path, cfg: FitConfig, resume: bool = False,
        on_step: Callable[[dict], None] | None = None, device: str | None = None) -> dict:
    """Train; returns the last logged metrics. Writes config.json, metrics.jsonl, checkpoints/, model.pt."""
    from tritool.model.losses import ReconstructionLoss

    d = init_distributed()
    run_dir = Path(run_dir)
    dev = torch.device(device or (f"cuda:{d.local_rank}" if torch.cuda.is_available() else "cpu"))
    tc = cfg.train

    start = 0
    state = None
    if resume:
        cks = checkpoints(run_dir)
        if not cks:
            raise TritoolError("--resume: no checkpoints in run directory", run_dir / CKPT_DIR)
        state = load_checkpoint(cks[-1])
        saved = fit_config_from_dict(state["config"])
        cfg = saved  # resume continues the saved run exactly
        tc = cfg.train
        start = int(state["step"])
    elif (run_dir / CONFIG).exists() and checkpoints(run_dir):
        raise TritoolError("run directory already has checkpoints; use --resume or a new --out", run_dir)

    dataset = FrameDataset(data, split="train", cameras=tc.cams, image_hw=tuple(cfg.model.image_hw),
                           with_depth=tc.lambda_depth > 0,
                           scenes=_train_scenes(data, tc.val_scenes))
    torch.manual_seed(tc.seed)
    model = build_model(cfg).to(dev)
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
    net = model
    if d.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[d.local_rank] if dev.type == "cuda" else None)
    loss_fn = ReconstructionLoss(lambda_lpips=tc.lambda_lpips if tc.lpips_patches else 0.0,
                                 lambda_l1=tc.lambda_l1, lambda_depth=tc.lambda_depth).to(dev)

    if d.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run_dir / CONFIG, {**fit_config_to_dict(cfg), "data": str(data),
                                             "cameras": dataset.cameras, "train_scenes": sorted({r.scene for r in dataset.refs}),
                                             "tritool_version": __version__})
    sampler = StepBatchSampler(len(dataset), tc.frames_per_step, tc.seed, start, tc.steps, d)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=tc.num_workers,
                                         persistent_workers=False)
    step = start
    last: dict = {}
    interrupted = False
    prev_handler = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)  # a killed job (Slurm, k8s) saves like Ctrl-C
    try:
        t_last = time.perf_counter()
        for batch in loader:
            g = step_generator(tc.seed, step, d.rank)
            torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=g)))
            batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in batch.items()}
            origins, dirs, target, target_depth, n_rand = select_rays(
                batch, tc.rays_per_step, tc.lpips_patches, tc.patch_size, tc.patch_stride, g)
            for group in optimizer.param_groups:
                group["lr"] = lr_at(step, tc)
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=dev.type == "cuda"):
                out = net(batch["images"], batch["K"], batch["T_ego_cam"], origins.to(dev), dirs.to(dev))
            loss, parts = _loss(loss_fn, out, target, target_depth, n_rand, tc)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            optimizer.step()
            step += 1
            with torch.no_grad():
                mse = torch.mean((out["rgb"][:, :n_rand].float() - target[:, :n_rand]) ** 2)
            now = time.perf_counter()
            dt, t_last = now - t_last, now
            last = {"step": step, "loss": float(loss.detach()), **{k: float(v) for k, v in parts.items()},
                    "train_psnr": float(-10 * torch.log10(mse.clamp_min(1e-10))), "grad_norm": float(gnorm),
                    "lr": lr_at(step - 1, tc), "step_time_s": dt,
                    "rays_per_s": origins.shape[0] * origins.shape[1] * d.world / max(dt, 1e-9)}
            if d.is_main:
                if step % tc.log_every == 0 or step == tc.steps or step == start + 1:
                    with open(run_dir / METRICS, "a") as f:
                        f.write(json.dumps(last) + "\n")
                if step % tc.checkpoint_every == 0 and step < tc.steps:
                    _checkpoint(run_dir, model, optimizer, step, cfg, tc.keep_checkpoints)
                if on_step:
                    on_step(last)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGTERM, prev_handler)
    if d.is_main:
        if step > start or interrupted:
            _checkpoint(run_dir, model, optimizer, step, cfg, tc.keep_checkpoints)
        if not interrupted and step >= tc.steps:
            save_checkpoint(run_dir / FINAL, model, None, step, cfg)
    if d.world > 1:
        _write_sync_report(model, run_dir, d)
    if interrupted:
        raise KeyboardInterrupt(f"checkpoint saved at step {step}")
    return last


def _loss(loss_fn, out: dict, target, target_depth, n_rand: int, tc):
    """Paper loss: L1 on the random rays, LPIPS on the rendered patches, depth L1 on the random rays."""
    rgb = out["rgb"].float()
    B = rgb.shape[0]
    pred_p = targ_p = None
    if tc.lpips_patches:
        P = tc.patch_size
        pred_p = rgb[:, n_rand:].reshape(B * tc.lpips_patches, P, P, 3).permute(0, 3, 1, 2)
        targ_p = target[:, n_rand:].reshape(B * tc.lpips_patches, P, P, 3).permute(0, 3, 1, 2)
    return loss_fn(rgb[:, :n_rand], target[:, :n_rand], pred_p, targ_p,
                   out["depth"][:, :n_rand].float() if target_depth is not None else None,
                   target_depth[:, :n_rand] if target_depth is not None else None)


def _checkpoint(run_dir, model, optimizer, step, cfg, keep):
    save_checkpoint(run_dir / CKPT_DIR / f"step-{step:07d}.pt", model, optimizer, step, cfg)
    for old in checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)


def _train_scenes(data: Path, val_scenes: list[str] | None) -> list[str] | None:
    if not val_scenes:
        return None  # the manifest's train split
    from tritool.data.shards import ShardSet

    all_scenes = ShardSet(data).scenes()
    unknown = sorted(set(val_scenes) - set(all_scenes))
    if unknown:
        raise TritoolError(f"--val-scenes: unknown scene(s) {unknown}; have {all_scenes}", data)
    train = [s for s in all_scenes if s not in val_scenes]
    if not train:
        raise TritoolError("--val-scenes leaves no scene to train on", data)
    return train


def _raise_keyboard_interrupt(signum, frame):
    raise KeyboardInterrupt


def _write_sync_report(model, run_dir: Path, d: DistInfo) -> None:
    """Every rank's parameter checksum, gathered on rank 0: DDP replicas must be identical."""
    with torch.no_grad():
        local = torch.stack([p.detach().double().sum() for p in model.parameters()]).sum().cpu()
    gathered = [torch.zeros_like(local) for _ in range(d.world)]
    dist.all_gather(gathered, local)
    if d.is_main:
        write_json_atomic(Path(run_dir) / "ddp_sync.json", {"world": d.world, "param_checksums": [float(x) for x in gathered]})
    dist.barrier()
