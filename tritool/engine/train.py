"""`tritool fit`: train the triplane autoencoder from shards (CPU or GPU, one process or DDP via torchrun).

Determinism and exact resume: every source of randomness in a step (which frames, which rays and patches,
stratified jitter in the renderer) is seeded from (seed, step, rank), so a run resumed from a checkpoint
at step k replays steps k+1.. exactly as an uninterrupted run would (bit-for-bit on CPU).

Time budget (`train.time_budget_s`, `fit --time-budget-min`): the run times its steps until the end of the
lr warm-up (at least BUDGET_PROBE_STEPS; the speed over the second half of that window, so start-up does not
count), then fixes its step count once to what fits the rest of the budget
at that speed (BUDGET_MARGIN of it, never more than train.steps) and records it (config.json `train.steps`
and `time_budget`). Warm-up lr does not depend on the total, so the run is then exactly `--steps <planned>`:
same cosine ending at its floor, same determinism, same exact resume (a resume keeps the plan and the
time already spent). Should the machine slow down after the plan, the run stops at the budget anyway and
says so (model.pt records `stopped_by`).
"""

from __future__ import annotations

import dataclasses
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
from tritool.atomic import write_json_atomic
from tritool.data.dataset import FrameDataset, FrameLoader
from tritool.engine.checkpoint import (CKPT_DIR, CONFIG, FINAL, METRICS, build_model, checkpoints, config_of,  # noqa: F401
                                       load_checkpoint, load_model, run_artefacts, run_config, save_checkpoint)
from tritool.engine.config import FitConfig
from tritool.errors import TritoolError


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


# ------------------------------------------------------------------------------------------ run directory


def check_run_dir(run_dir: Path, resume: bool) -> None:
    """Refuse, before any work, an --out that would overwrite a run: a file, or a folder holding any run
    artefact (model.pt, config.json, metrics.jsonl, checkpoints/) without --resume."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise TritoolError("--out is an existing file, not a run directory", run_dir)
    found = run_artefacts(run_dir)
    if resume:
        if not checkpoints(run_dir):
            raise TritoolError("--resume: no checkpoints in run directory", run_dir / CKPT_DIR)
    elif found:
        raise TritoolError(f"already holds a run ({', '.join(found)}); use --resume to continue it, or another --out",
                           run_dir)


def run_scenes(data: Path, val_scenes: list[str] | None) -> tuple[list[str], list[str]]:
    """(train_scenes, heldout_scenes) of a new run. The held-out rule (SPEC §1): a run holds out every scene
    the manifest does not put in its train split (its val scenes) and every --val-scenes scene, and trains
    on exactly the rest. So a scene the manifest calls val is never trained on, whatever the options."""
    from tritool.data.shards import ShardSet

    ds = ShardSet(data)
    all_scenes = ds.scenes()
    asked = set(val_scenes or [])
    unknown = sorted(asked - set(all_scenes))
    if unknown:
        raise TritoolError(f"--val-scenes: unknown scene(s) {unknown}; have {all_scenes}", data)
    train = sorted(s for s in ds.scenes("train") if s not in asked)
    heldout = sorted(s for s in all_scenes if s not in set(train))
    if not train:
        raise TritoolError(f"no scene left to train on: held out {heldout} (the manifest's val split and "
                           "--val-scenes)", data)
    return train, heldout


class FitInterrupted(KeyboardInterrupt):
    """Ctrl-C / SIGTERM during fit: says what was saved (a checkpoint path, or None when no step ran)."""

    def __init__(self, step: int, start: int, steps: int, saved: Path | None):
        self.step, self.start, self.steps, self.saved = step, start, steps, saved
        super().__init__(self.message())

    def message(self) -> str:
        if self.saved is not None:
            return (f"interrupted at step {self.step} of {self.steps}: checkpoint saved ({self.saved}); "
                    "rerun with --resume to continue")
        if self.start == 0:
            return "interrupted before the first step: nothing was saved; rerun the same command to start"
        return (f"interrupted before step {self.start + 1} of {self.steps}: nothing new saved (the checkpoint at "
                f"step {self.start} is kept); rerun with --resume to continue")


# ------------------------------------------------------------------------------------------ time budget

BUDGET_PROBE_STEPS = 5  # steps timed at least before a time budget fixes the step count
BUDGET_MARGIN = 0.95  # the plan uses this fraction of the remaining budget (step times vary on busy machines)


def budget_plan_step(tc) -> int:
    """The step after which a time-budgeted run fixes its step count: the end of the lr warm-up (warm-up
    lr does not depend on the total, so the run equals `--steps <planned>` exactly), at least a few steps
    (with a warm-up shorter than BUDGET_PROBE_STEPS the steps between use the requested total's cosine)."""
    return max(int(tc.warmup_steps), BUDGET_PROBE_STEPS)


def planned_steps(step: int, elapsed_s: float, budget_s: float, sec_per_step: float, max_steps: int,
                  margin: float = BUDGET_MARGIN) -> int:
    """Total steps that fit the budget at the measured speed: step + what the rest of the budget buys,
    never more than the requested steps and never fewer than those already done."""
    left = max(0.0, budget_s - elapsed_s) * margin
    return int(min(max_steps, step + math.floor(left / max(sec_per_step, 1e-9))))


def _from_rank0(values: list[float], d: DistInfo, dev) -> list[float]:
    """Rank 0's values on every rank (time-based decisions must agree, or DDP ranks deadlock)."""
    if d.world <= 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=dev)
    dist.broadcast(t, src=0)
    return t.tolist()


# ------------------------------------------------------------------------------------------ the loop


def fit(data: Path, run_dir: Path, cfg: FitConfig, resume: bool = False,
        on_step: Callable[[dict], None] | None = None, device: str | None = None,
        on_event: Callable[[str, dict], None] | None = None, clock: Callable[[], float] = time.perf_counter) -> dict:
    """Train; returns the last logged metrics. Writes config.json, metrics.jsonl, checkpoints/, model.pt.

    on_event("start", {start, steps, resumed}) before the first step, ("plan", {...}) when a time budget
    fixes the step count. `clock` is the wall clock the time budget reads (tests pass a fake one).
    Ctrl-C / SIGTERM raise FitInterrupted after saving a checkpoint when a step ran.
    """
    from tritool.data.shards import ShardSet
    from tritool.model.losses import ReconstructionLoss

    d = init_distributed()
    run_dir = Path(run_dir)
    dev = torch.device(device or (f"cuda:{d.local_rank}" if torch.cuda.is_available() else "cpu"))
    check_run_dir(run_dir, resume)
    if d.world > 1:
        dist.barrier()  # every rank has looked at --out before rank 0 writes into it

    start, state, elapsed0, saved_cameras = 0, None, 0.0, None
    if resume:
        ck = checkpoints(run_dir)[-1]
        state = load_checkpoint(ck)
        cfg = config_of(state, ck)  # resume continues the saved run exactly
        saved = state["config"]
        train_scenes, heldout = saved.get("train_scenes"), saved.get("heldout_scenes")
        if train_scenes is None:
            raise TritoolError("checkpoint does not record its train_scenes (written by an older tritool); "
                               "start a new run", ck)
        missing = sorted(set(train_scenes) - set(ShardSet(data).scenes()))
        if missing:
            raise TritoolError(f"--resume: the run trained on scene(s) {missing}, which --data lacks", data)
        start, elapsed0 = int(state["step"]), float(state.get("train_elapsed_s", 0.0))
        budget = dict(saved.get("time_budget") or {})
        saved_cameras = saved.get("cameras")
    else:
        train_scenes, heldout = run_scenes(data, cfg.train.val_scenes)
        budget = {}
    tc = cfg.train
    if tc.time_budget_s and not budget:
        budget = {"budget_s": float(tc.time_budget_s), "requested_steps": tc.steps, "planned_steps": None}

    created_dir = not run_dir.exists()
    wrote_config = False
    step = start
    last: dict = {}
    interrupted = False
    stop_reason = None
    prev_handler = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)  # a killed job (Slurm, k8s) saves like Ctrl-C
    try:
        dataset = FrameDataset(data, split="train", cameras=tc.cams, image_hw=tuple(cfg.model.image_hw),
                               with_depth=tc.lambda_depth > 0, scenes=train_scenes,
                               motion_compensation=tc.motion_compensation, max_pixels=tc.max_image_pixels)
        if saved_cameras is not None and dataset.cameras != saved_cameras:
            raise TritoolError(f"--resume: the run trained on cameras {saved_cameras}, --data gives {dataset.cameras}", data)
        run = {"data": str(data), "cameras": dataset.cameras, "train_scenes": train_scenes,
               "heldout_scenes": heldout, "tritool_version": __version__}
        if budget:
            run["time_budget"] = budget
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
            write_json_atomic(run_dir / CONFIG, run_config(cfg, run))
            wrote_config = True
        sampler = StepBatchSampler(len(dataset), tc.frames_per_step, tc.seed, start, tc.steps, d)
        loader = FrameLoader(dataset, batch_sampler=sampler, workers=tc.num_workers, device=dev)  # decodes ahead
        if on_event:
            on_event("start", {"start": start, "steps": tc.steps, "resumed": resume})
        t_loop0 = clock()
        # (step, elapsed) where the budget's speed measurement starts: half-way from this process's first step
        # to the plan step, so start-up (loader workers importing torch beside the first steps) is not counted
        speed_from = start + max(1, (budget_plan_step(tc) - start) // 2)
        first_done_at = None
        if budget and elapsed0 >= budget["budget_s"] and step < tc.steps:
            stop_reason = "time_budget"
        batches = iter(loader)
        while step < tc.steps and stop_reason is None:
            t0 = clock()
            try:
                batch = next(batches)
            except StopIteration:
                break
            t_data = clock()
            g = step_generator(tc.seed, step, d.rank)
            torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=g)))
            batch = {k: v.to(dev, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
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
            now = clock()
            dt = now - t0
            elapsed = elapsed0 + (now - t_loop0)
            last = {"step": step, "loss": float(loss.detach()), **{k: float(v) for k, v in parts.items()},
                    "train_psnr": float(-10 * torch.log10(mse.clamp_min(1e-10))), "grad_norm": float(gnorm),
                    "lr": lr_at(step - 1, tc), "step_time_s": dt, "data_wait_s": t_data - t0,
                    "rays_per_s": origins.shape[0] * origins.shape[1] * d.world / max(dt, 1e-9),
                    "steps_total": tc.steps, "train_elapsed_s": elapsed, **_device_memory(dev)}
            if budget:
                if first_done_at is None or step <= speed_from:
                    first_done_at = (step, elapsed)
                cfg, stop_reason = _apply_budget(cfg, budget, step, elapsed, first_done_at, d, dev, last)
                tc = cfg.train
                if last.get("planned_steps") is not None:
                    run["time_budget"] = budget
                    if d.is_main:
                        write_json_atomic(run_dir / CONFIG, run_config(cfg, run))
                    if on_event:
                        on_event("plan", dict(budget))
            if d.is_main:
                if step % tc.log_every == 0 or step == tc.steps or step == start + 1 or stop_reason:
                    with open(run_dir / METRICS, "a") as f:
                        f.write(json.dumps(last) + "\n")
                if step % tc.checkpoint_every == 0 and step < tc.steps and not stop_reason:
                    _checkpoint(run_dir, model, optimizer, step, cfg, run, tc.keep_checkpoints, elapsed)
                if on_step:
                    on_step(last)
    except KeyboardInterrupt:
        interrupted = True
    except BaseException:
        if step == start and d.is_main:
            _forget_unstarted_run(run_dir, created_dir, wrote_config and not resume)
        raise
    finally:
        signal.signal(signal.SIGTERM, prev_handler)
    saved = None
    if d.is_main:
        if step > start:
            elapsed = elapsed0 + (clock() - t_loop0)
            saved = _checkpoint(run_dir, model, optimizer, step, cfg, run, tc.keep_checkpoints, elapsed)
        elif interrupted:
            _forget_unstarted_run(run_dir, created_dir, wrote_config and not resume)
        if not interrupted and (step >= tc.steps or stop_reason) and (step > start or not (run_dir / FINAL).exists()):
            if stop_reason:
                run = {**run, "stopped_by": stop_reason, "stopped_at_step": step}
            save_checkpoint(run_dir / FINAL, model, None, step, cfg, run)
    if d.world > 1:
        _write_sync_report(model, run_dir, d)
    if interrupted:
        raise FitInterrupted(step, start, tc.steps, saved)
    if stop_reason:
        last = {**last, "stopped_by": stop_reason}
    return last


def _device_memory(dev) -> dict:
    """Peak GPU memory so far (MB) on CUDA: what PyTorch allocated and what its caching allocator holds."""
    if dev.type != "cuda":
        return {}
    return {"gpu_max_allocated_mb": torch.cuda.max_memory_allocated(dev) / 2**20,
            "gpu_max_reserved_mb": torch.cuda.max_memory_reserved(dev) / 2**20}


def _apply_budget(cfg: FitConfig, budget: dict, step: int, elapsed: float, first_done_at: tuple[int, float],
                  d: DistInfo, dev, record: dict) -> tuple[FitConfig, str | None]:
    """A time-budgeted run, after a step: fix the step count once at `budget_plan_step` from the measured
    speed (from then on the run is exactly `fit --steps <planned>`: the cosine ends at its floor on time),
    and stop at the budget if the machine slowed down after the plan. Updates `budget` and `record`."""
    tc = cfg.train
    if budget.get("planned_steps") is None and step >= budget_plan_step(tc):
        s0, e0 = first_done_at
        sec_per_step = (elapsed - e0) / (step - s0) if step > s0 else elapsed / max(step, 1)
        n = planned_steps(step, elapsed, budget["budget_s"], sec_per_step, tc.steps)
        n_f, sec_per_step = _from_rank0([float(n), sec_per_step], d, dev)
        n = int(n_f)
        budget.update(planned_steps=n, planned_at_step=step, sec_per_step=sec_per_step)
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(tc, steps=n))
        record["planned_steps"] = record["steps_total"] = n
    over = _from_rank0([float(elapsed >= budget["budget_s"])], d, dev)[0] > 0
    return cfg, ("time_budget" if over and step < cfg.train.steps else None)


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


def _checkpoint(run_dir, model, optimizer, step, cfg, run, keep, elapsed) -> Path:
    path = run_dir / CKPT_DIR / f"step-{step:07d}.pt"
    save_checkpoint(path, model, optimizer, step, cfg, run, extra={"train_elapsed_s": float(elapsed)})
    for old in checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def _forget_unstarted_run(run_dir: Path, created_dir: bool, remove_config: bool) -> None:
    """A new run that stopped before its first step leaves nothing behind (else the next try would be
    refused as a run to --resume that has no checkpoint)."""
    if remove_config:
        (run_dir / CONFIG).unlink(missing_ok=True)
    if created_dir and run_dir.is_dir() and not any(run_dir.iterdir()):
        run_dir.rmdir()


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
