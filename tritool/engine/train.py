"""`tritool fit`: train the triplane autoencoder from shards (CPU or GPU, one process or DDP via torchrun).

Determinism and exact resume: every source of randomness in a step (which frames, which rays and patches,
stratified jitter in the renderer) is seeded from (seed, step, rank), so a run resumed from a checkpoint
at step k replays steps k+1.. exactly as an uninterrupted run would (bit-for-bit on CPU).

Threads (engine/threads.py): a new run uses `train.threads` (--threads), else an OMP_NUM_THREADS the user
set, else one thread per core found idle at its start; the count is saved (`thread_choice`) and a resume
sets it again (results depend on it).

Time budget (`train.time_budget_s`, `fit --time-budget-min`; engine/time_budget.py): the step count is planned
at the end of the warm-up and re-planned as the measured speed changes, the cosine following each plan to
its floor; every plan is recorded (config.json and each checkpoint `time_budget`), so a resume replays
them. Should the machine slow down faster than the plans can follow, the run stops at the budget and
says so (model.pt records `stopped_by`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist

from tritool import __version__
from tritool.atomic import write_bytes_atomic, write_json_atomic
from tritool.data.dataset import FrameDataset, FrameLoader
from tritool.engine.time_budget import (BUDGET_MARGIN, BUDGET_PROBE_STEPS, Plan, TimeBudget,  # noqa: F401
                                   budget_plan_step, planned_steps)
from tritool.engine.checkpoint import (CKPT_DIR, CONFIG, FINAL, METRICS, build_model, checkpoints, config_of,  # noqa: F401
                                       load_checkpoint, load_model, run_artefacts, run_config, save_checkpoint)
from tritool.engine.config import FitConfig
from tritool import machine
from tritool.engine.threads import ThreadChoice, check_threads, resolve_threads
from tritool.errors import TritoolError
from tritool.model.render.rays import select_rays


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


def lr_at(step: int, cfg, budget: TimeBudget | None = None) -> float:
    """Linear warm-up then cosine decay to lr * min_lr_ratio at cfg.steps, or, in a time-budgeted run, along
    its plans (`TimeBudget.progress`)."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if budget is not None:
        progress = budget.progress(step, cfg.warmup_steps)
    else:
        progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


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
    from tritool.data.frame_shards import ShardSet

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


# ------------------------------------------------------------------------------------------ checks


def check_new_run(cfg: FitConfig) -> None:
    """What a new run's configuration must satisfy, checked before anything is written."""
    steps = cfg.train.steps
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise TritoolError(f"train.steps must be a whole number of steps, at least 1; got {steps!r}")
    if cfg.train.threads is not None:
        check_threads(cfg.train.threads, "train.threads")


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

    on_event("start", {start, steps, resumed, threads, threads_chosen}) before the first step, ("plan",
    {...}) when a time budget plans or re-plans the step count. `clock` is the wall clock the time budget
    reads (tests pass a fake one). Sets torch's intra-op thread count for the run (restored on return).
    Ctrl-C / SIGTERM raise FitInterrupted after saving a checkpoint when a step ran.
    """
    threads_before = torch.get_num_threads()
    try:
        return _fit(data, run_dir, cfg, resume, on_step, device, on_event, clock)
    finally:
        torch.set_num_threads(threads_before)


@dataclass
class _Fit:
    """One fit process's state, shared by its phases: where it starts (a new run, or a resumed one), its
    set-up (data, model, optimizer, loader), the loop, and what it saves at the end."""

    data: Path
    run_dir: Path
    cfg: FitConfig
    d: DistInfo
    dev: torch.device
    resume: bool
    clock: Callable[[], float]
    start: int = 0
    step: int = 0
    state: dict | None = None  # the checkpoint resumed from
    elapsed0: float = 0.0  # training seconds before this process
    saved_cameras: list[str] | None = None
    budget: TimeBudget | None = None
    train_scenes: list[str] | None = None
    heldout: list[str] | None = None
    threads: ThreadChoice | None = None
    first_choice: dict | None = None  # the thread record of the run's first process (a resume keeps it)
    n_threads: int = 1
    run: dict = field(default_factory=dict)  # the run's facts, saved with its config
    model: object = None
    optimizer: object = None
    net: object = None
    loss_fn: object = None
    loader: object = None
    last: dict = field(default_factory=dict)
    stop_reason: str | None = None
    t_loop0: float = 0.0
    created_dir: bool = False
    wrote_config: bool = False


def _fit(data, run_dir, cfg, resume, on_step, device, on_event, clock) -> dict:
    d = init_distributed()
    f = _Fit(data, Path(run_dir), cfg, d,
             torch.device(device or (f"cuda:{d.local_rank}" if torch.cuda.is_available() else "cpu")), resume, clock)
    if not resume:
        check_new_run(cfg)
    check_run_dir(f.run_dir, resume)
    if d.world > 1:
        dist.barrier()  # every rank has looked at --out before rank 0 writes into it
    if resume:
        _resume_from_checkpoint(f)
    else:
        f.train_scenes, f.heldout = run_scenes(data, cfg.train.val_scenes)
        f.threads = resolve_threads(cfg.train.threads)
    _settle_threads(f)
    f.created_dir = not f.run_dir.exists()
    interrupted = False
    prev_handler = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)  # a killed job (Slurm, k8s) saves like Ctrl-C
    try:
        _set_up(f, on_event)
        _loop(f, on_step, on_event)
    except KeyboardInterrupt:
        interrupted = True
    except BaseException:
        if f.step == f.start and d.is_main:
            _forget_unstarted_run(f.run_dir, f.created_dir, f.wrote_config and not resume)
        raise
    finally:
        signal.signal(signal.SIGTERM, prev_handler)
    return _finish(f, interrupted)


def _resume_from_checkpoint(f: _Fit) -> None:
    """A resume continues the saved run exactly: its config, scenes, cameras, step, time budget and threads."""
    from tritool.data.frame_shards import ShardSet

    ck = checkpoints(f.run_dir)[-1]
    f.state = load_checkpoint(ck)
    f.cfg = config_of(f.state, ck)
    saved = f.state["config"]
    f.train_scenes, f.heldout = saved.get("train_scenes"), saved.get("heldout_scenes")
    if f.train_scenes is None:
        raise TritoolError("checkpoint does not record its train_scenes (written by an older tritool); "
                           "start a new run", ck)
    missing = sorted(set(f.train_scenes) - set(ShardSet(f.data).scenes()))
    if missing:
        raise TritoolError(f"--resume: the run trained on scene(s) {missing}, which --data lacks", f.data)
    f.start, f.elapsed0 = int(f.state["step"]), float(f.state.get("train_elapsed_s", 0.0))
    if saved.get("time_budget"):
        f.budget = TimeBudget.from_record(saved["time_budget"], budget_plan_step(f.cfg.train), f.start,
                                          f.state.get("budget_window_s") or (), later=_saved_budget(f.run_dir), where=ck)
    f.saved_cameras = saved.get("cameras")
    first_choice = saved.get("thread_choice") if isinstance(saved.get("thread_choice"), dict) else None
    if first_choice is not None and "threads" in first_choice:
        f.threads = ThreadChoice(check_threads(first_choice["threads"], f"{ck}: thread_choice.threads"),
                                 "the run's record", machine.cores_per_process())
        f.first_choice = first_choice
    else:  # a run from before the count was recorded ran with torch's default
        f.threads = ThreadChoice(torch.get_num_threads(), "torch's default (the run recorded no count)",
                                 machine.cores_per_process())


def _settle_threads(f: _Fit) -> None:
    """Every rank takes rank 0's thread count; the run keeps how it was chosen at its start."""
    f.n_threads = int(_from_rank0([float(f.threads.threads)], f.d, f.dev)[0])
    f.first_choice = f.first_choice or {**f.threads.as_dict(), "threads": f.n_threads}
    tc = f.cfg.train
    if tc.time_budget_s and f.budget is None:
        f.budget = TimeBudget(tc.time_budget_s, tc.steps, budget_plan_step(tc))
    torch.set_num_threads(f.n_threads)
    f.step = f.start


def _set_up(f: _Fit, on_event) -> None:
    """Data, model, optimizer, loss and loader; config.json written (rank 0)."""
    from tritool.model.losses import ReconstructionLoss

    cfg, tc, d = f.cfg, f.cfg.train, f.d
    dataset = FrameDataset(f.data, split="train", cameras=tc.cams, image_hw=tuple(cfg.model.image_hw),
                           with_depth=tc.lambda_depth > 0, scenes=f.train_scenes,
                           motion_compensation=tc.motion_compensation, max_pixels=tc.max_image_pixels)
    if f.saved_cameras is not None and dataset.cameras != f.saved_cameras:
        raise TritoolError(f"--resume: the run trained on cameras {f.saved_cameras}, --data gives {dataset.cameras}",
                           f.data)
    f.run = {"data": str(f.data), "cameras": dataset.cameras, "train_scenes": f.train_scenes,
             "heldout_scenes": f.heldout, "thread_choice": f.first_choice, "tritool_version": __version__}
    if f.budget:
        f.run["time_budget"] = f.budget.record()
    torch.manual_seed(tc.seed)
    f.model = build_model(cfg).to(f.dev)
    f.optimizer = torch.optim.AdamW(f.model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    if f.state is not None:
        f.model.load_state_dict(f.state["model"])
        f.optimizer.load_state_dict(f.state["optimizer"])
    f.net = f.model
    if d.world > 1:
        f.net = torch.nn.parallel.DistributedDataParallel(f.model, device_ids=[d.local_rank] if f.dev.type == "cuda"
                                                          else None)
    f.loss_fn = ReconstructionLoss(lambda_lpips=tc.lambda_lpips if tc.lpips_patches else 0.0,
                                   lambda_l1=tc.lambda_l1, lambda_depth=tc.lambda_depth).to(f.dev)
    if d.is_main:
        f.run_dir.mkdir(parents=True, exist_ok=True)
        _write_config(f.run_dir, cfg, f.run, f.budget)
        f.wrote_config = True
        if f.resume:
            _keep_log_upto(f.run_dir / METRICS, f.start)
    # a time budget may plan more steps later (never more than the requested)
    sampler = StepBatchSampler(len(dataset), tc.frames_per_step, tc.seed, f.start,
                               f.budget.requested if f.budget else tc.steps, d)
    f.loader = FrameLoader(dataset, batch_sampler=sampler, workers=tc.num_workers, device=f.dev)  # decodes ahead
    if on_event:
        on_event("start", {"start": f.start, "steps": tc.steps, "resumed": f.resume, "threads": f.n_threads,
                           "threads_chosen": f.threads.describe()})


def _loop(f: _Fit, on_step, on_event) -> None:
    """Steps until the schedule (or the time budget) ends; each logged, checkpointed and reported."""
    f.t_loop0 = f.clock()
    if f.budget:
        f.budget.start_process(f.start, f.elapsed0)
        if f.elapsed0 >= f.budget.budget_s and f.step < f.cfg.train.steps:
            f.stop_reason = "time_budget"
    batches = iter(f.loader)
    while f.step < f.cfg.train.steps and f.stop_reason is None:
        t0 = f.clock()
        try:
            batch = next(batches)
        except StopIteration:
            break
        t_data = f.clock()
        f.last = _train_step(f, batch, t0, t_data)
        if f.budget:
            _follow_budget(f, on_event)
        tc = f.cfg.train
        if f.d.is_main:
            if f.step % tc.log_every == 0 or f.step == tc.steps or f.step == f.start + 1 or f.stop_reason:
                with open(f.run_dir / METRICS, "a") as fh:
                    fh.write(json.dumps(f.last) + "\n")
            if f.step % tc.checkpoint_every == 0 and f.step < tc.steps and not f.stop_reason:
                _checkpoint(f.run_dir, f.model, f.optimizer, f.step, f.cfg, f.run, tc.keep_checkpoints,
                            f.last["train_elapsed_s"], f.budget)
            if on_step:
                on_step(f.last)


def _train_step(f: _Fit, batch: dict, t0: float, t_data: float) -> dict:
    """One optimiser step on a batch of frames (rays seeded by (seed, step, rank)); its logged metrics."""
    tc, dev = f.cfg.train, f.dev
    g = step_generator(tc.seed, f.step, f.d.rank)
    torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=g)))
    batch = {k: v.to(dev, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
    origins, dirs, target, target_depth, n_rand = select_rays(
        batch, tc.rays_per_step, tc.lpips_patches, tc.patch_size, tc.patch_stride, g)
    lr = lr_at(f.step, tc, f.budget)
    for group in f.optimizer.param_groups:
        group["lr"] = lr
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=dev.type == "cuda"):
        out = f.net(batch["images"], batch["K"], batch["T_ego_cam"], origins.to(dev), dirs.to(dev))
    loss, parts = _loss(f.loss_fn, out, target, target_depth, n_rand, tc)
    f.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_(f.model.parameters(), tc.grad_clip)
    f.optimizer.step()
    f.step += 1
    with torch.no_grad():
        mse = torch.mean((out["rgb"][:, :n_rand].float() - target[:, :n_rand]) ** 2)
    now = f.clock()
    dt = now - t0
    return {"step": f.step, "loss": float(loss.detach()), **{k: float(v) for k, v in parts.items()},
            "train_psnr": float(-10 * torch.log10(mse.clamp_min(1e-10))), "grad_norm": float(gnorm),
            "lr": lr, "step_time_s": dt, "data_wait_s": t_data - t0,
            "rays_per_s": origins.shape[0] * origins.shape[1] * f.d.world / max(dt, 1e-9),
            "steps_total": tc.steps, "train_elapsed_s": f.elapsed0 + (now - f.t_loop0), **_device_memory(dev)}


def _follow_budget(f: _Fit, on_event) -> None:
    """After a step of a time-budgeted run: accept a (re-)plan of the step count, or stop at the budget."""
    plan, over = _budget_step(f.budget, f.step, f.last["train_elapsed_s"], f.d, f.dev)
    if plan is not None:
        first, replayed = not f.budget.plans, bool(f.budget.replay)
        f.budget.accept(plan)
        f.cfg = dataclasses.replace(f.cfg, train=dataclasses.replace(f.cfg.train, steps=plan.steps))
        f.last["planned_steps"] = f.last["steps_total"] = plan.steps
        f.run["time_budget"] = f.budget.record()
        if f.d.is_main:
            _write_config(f.run_dir, f.cfg, f.run, f.budget)
        if on_event:
            on_event("plan", {"budget_s": f.budget.budget_s, "requested_steps": f.budget.requested,
                              **plan.as_dict(), "first": first, "replayed": replayed})
    if over and f.step < f.cfg.train.steps:
        f.stop_reason = "time_budget"


def _finish(f: _Fit, interrupted: bool) -> dict:
    """The last checkpoint and model.pt (rank 0), the DDP sync report; FitInterrupted after an interruption."""
    tc = f.cfg.train
    saved = None
    if f.d.is_main:
        if f.step > f.start:
            elapsed = f.elapsed0 + (f.clock() - f.t_loop0)
            saved = _checkpoint(f.run_dir, f.model, f.optimizer, f.step, f.cfg, f.run, tc.keep_checkpoints, elapsed,
                                f.budget)
        elif interrupted:
            _forget_unstarted_run(f.run_dir, f.created_dir, f.wrote_config and not f.resume)
        if not interrupted and (f.step >= tc.steps or f.stop_reason) and (f.step > f.start or
                                                                           not (f.run_dir / FINAL).exists()):
            run = {**f.run, "stopped_by": f.stop_reason, "stopped_at_step": f.step} if f.stop_reason else f.run
            save_checkpoint(f.run_dir / FINAL, f.model, None, f.step, f.cfg, run)
    if f.d.world > 1:
        _write_sync_report(f.model, f.run_dir, f.d)
    if interrupted:
        raise FitInterrupted(f.step, f.start, tc.steps, saved)
    return {**f.last, "stopped_by": f.stop_reason} if f.stop_reason else f.last


def _device_memory(dev) -> dict:
    """Peak GPU memory so far (MB) on CUDA: what PyTorch allocated and what its caching allocator holds."""
    if dev.type != "cuda":
        return {}
    return {"gpu_max_allocated_mb": torch.cuda.max_memory_allocated(dev) / 2**20,
            "gpu_max_reserved_mb": torch.cuda.max_memory_reserved(dev) / 2**20}


def _budget_step(budget: TimeBudget, step: int, elapsed: float, d: DistInfo, dev) -> tuple[Plan | None, bool]:
    """After a step of a time-budgeted run: rank 0's plan to make now (or None) and whether the budget is
    spent, the same on every rank (time-based decisions must agree, or DDP ranks deadlock)."""
    plan = budget.propose(step, elapsed)
    vals = [1.0, float(plan.at_step), float(plan.steps), plan.sec_per_step] if plan else [0.0, 0.0, 0.0, 0.0]
    vals = _from_rank0(vals + [float(elapsed >= budget.budget_s)], d, dev)
    return (Plan(int(vals[1]), int(vals[2]), vals[3]) if vals[0] else None), vals[4] > 0


def _write_config(run_dir: Path, cfg: FitConfig, run: dict, budget: TimeBudget | None) -> None:
    """config.json: the run's config and facts; its time_budget also lists plans an interrupted process
    recorded that this resumed one has yet to replay (so a second interruption does not lose them)."""
    if budget is not None and budget.replay:
        run = {**run, "time_budget": budget.record(pending=True)}
    write_json_atomic(run_dir / CONFIG, run_config(cfg, run))


def _saved_budget(run_dir: Path) -> dict | None:
    """config.json's time_budget record (the plans made up to the interruption), None when unreadable."""
    try:
        with open(Path(run_dir) / CONFIG, "rb") as f:
            record = json.loads(f.read(MAX_CONFIG_BYTES)).get("time_budget")
    except (OSError, ValueError, AttributeError):
        return None
    return record if isinstance(record, dict) else None


MAX_CONFIG_BYTES = 16 << 20  # a config.json beyond this is not one tritool wrote (its plans are a few KB)
MAX_LOG_LINE = 1 << 20  # a metrics.jsonl line beyond this is not one fit wrote (~0.5 KB)


def _keep_log_upto(path: Path, step: int) -> None:
    """Before a resumed run from a checkpoint at `step` logs: metrics.jsonl keeps the steps up to `step`,
    each once (steps after the checkpoint are about to run again: an interrupted process may have logged
    them, and they would appear twice), and drops a torn last line (a process killed mid-write). Rewritten
    atomically, and only when that changes it."""
    if not path.exists():
        return
    kept: dict[int, bytes] = {}
    changed, prev = False, 0
    with open(path, "rb") as f:
        while True:
            line = f.readline(MAX_LOG_LINE)
            if not line:
                break
            if not line.endswith(b"\n"):  # torn, or longer than fit writes: drop it (and the rest of it)
                changed = True
                while line and not line.endswith(b"\n"):
                    line = f.readline(MAX_LOG_LINE)
                continue
            try:
                s = json.loads(line)["step"]
            except (ValueError, TypeError, KeyError):
                s = None
            if isinstance(s, bool) or not isinstance(s, int) or not 0 < s <= step or s in kept:
                changed = True
                continue
            changed |= s < prev
            prev = s
            kept[s] = line
    if changed:
        write_bytes_atomic(path, b"".join(kept[s] for s in sorted(kept)))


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


def _checkpoint(run_dir, model, optimizer, step, cfg, run, keep, elapsed, budget: TimeBudget | None) -> Path:
    path = run_dir / CKPT_DIR / f"step-{step:07d}.pt"
    extra = {"train_elapsed_s": float(elapsed)}
    if budget is not None:  # the speed window, so a resume decides as this process would have
        extra["budget_window_s"] = [float(x) for x in budget.window]
    save_checkpoint(path, model, optimizer, step, cfg, run, extra=extra)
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
