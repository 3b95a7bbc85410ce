"""`tritool fit --data SHARDS --out RUN [--preset cpu-small|cpu-real|paper] [--cams ...] [--steps N] [--threads N] [--resume]`."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, List, Optional

import typer

from tritool.cli.common import console, shown, user_errors
from tritool.cli.values import no_verify_option, split_list
from tritool.errors import TritoolError


def _at_least_one(n: int) -> int:
    if n < 1:
        raise TritoolError(f"--steps must be at least 1, got {n}")
    return n


def _minutes(m: float) -> float:
    if m <= 0:
        raise TritoolError(f"--time-budget-min must be positive, got {m}")
    return m * 60


def _threads(n: int) -> int:
    from tritool.engine.threads import check_threads

    return check_threads(n)


# The typed flags and the config field each sets (with its check or unit), applied after --set, so a flag
# wins over a --set of the same field. The field's own type checks the value (tritool.coerce).
FIT_FLAGS: dict[str, tuple[str, Callable]] = {
    "steps": ("train.steps", _at_least_one),
    "threads": ("train.threads", _threads),
    "cams": ("train.cams", str),
    "fsq_levels": ("fsq_levels", str),  # "8,5,5,5": a list of integers
    "val_scenes": ("train.val_scenes", split_list),
    "lambda_depth": ("train.lambda_depth", float),
    "time_budget_min": ("train.time_budget_s", _minutes),
    "workers": ("train.num_workers", int),
    "max_image_pixels": ("train.max_image_pixels", int),
}


def fit_cmd(
    data: Path = typer.Option(..., "--data", help="Shards directory (from tritool ingest)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory (config, checkpoints, metrics, model.pt)."),
    preset: str = typer.Option("cpu-small", help="cpu-small (laptop CPU) | cpu-real (real camera images on a CPU) | paper (GPU)."),
    cams: Optional[str] = typer.Option(None, help="4 | 7 | all | NAME,NAME (a number = first N in rig order)."),
    steps: Optional[int] = typer.Option(None, help="Training steps (overrides the preset; at least 1)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from the newest checkpoint in --out."),
    fsq_levels: Optional[str] = typer.Option(None, help="FSQ levels for discrete tokens, e.g. 8,5,5,5."),
    val_scenes: Optional[str] = typer.Option(None, help="Scenes to hold out besides the manifest's val split "
                                                       "(the run never trains on either)."),
    lambda_depth: Optional[float] = typer.Option(None, help="Weight of the depth L1 term (needs depth labels)."),
    set_: List[str] = typer.Option([], "--set", help="Override any field: train.lr=1e-3, train.rays_per_step=4096, "
                                                      "lifting.variant=grid, encoder.backbone=resnet18."),
    device: Optional[str] = typer.Option(None, help="cpu | cuda | cuda:1 (default: cuda when available)."),
    no_verify: bool = no_verify_option(),
    time_budget_min: Optional[float] = typer.Option(None, "--time-budget-min",
                                                    help="Wall-clock budget of training: the step count is planned "
                                                         "after the warm-up and re-planned as the speed changes, so "
                                                         "the schedule ends inside the budget (at most --steps)."),
    threads: Optional[int] = typer.Option(None, "--threads", help="Intra-op CPU threads (default: OMP_NUM_THREADS "
                                          "when set, else one per core idle at the start). Recorded; --resume "
                                          "uses the run's."),
    workers: Optional[int] = typer.Option(None, "--workers", help="DataLoader processes decoding images "
                                          "(default: min(4, cores - 1) per GPU/process)."),
    max_image_pixels: Optional[int] = typer.Option(None, "--max-image-pixels",
                                                   help="Refuse images whose header claims more pixels "
                                                        "(default: the preset's, 64,000,000)."),
):
    """Train the triplane autoencoder (paper §3.3: LPIPS + L1 in the paper preset, L1 in cpu-small). Ctrl-C saves a
    checkpoint; --resume continues."""
    from tritool.data.frame_shards import verifying_shards
    from tritool.engine.config import get_fit_preset, override_fit, set_fields
    from tritool.engine.train import FitInterrupted, check_new_run, fit

    with user_errors(), verifying_shards(not no_verify):
        given = {"steps": steps, "threads": threads, "cams": cams, "fsq_levels": fsq_levels or None,
                 "val_scenes": val_scenes or None, "lambda_depth": lambda_depth, "time_budget_min": time_budget_min,
                 "workers": workers, "max_image_pixels": max_image_pixels}
        given = {k: v for k, v in given.items() if v is not None}
        if resume and (set_ or given):
            console.print("[yellow]--resume continues the saved configuration; options other than --out are ignored[/]")
        cfg = override_fit(get_fit_preset(preset), list(set_))
        cfg = set_fields(cfg, {FIT_FLAGS[k][0]: FIT_FLAGS[k][1](v) for k, v in given.items()})
        if not resume:
            check_new_run(cfg)  # before the progress bar: a bad value is one line
        from tritool.cli.common import progress

        with progress() as bar:
            task = bar.add_task("fit", total=None, info="")

            def event(kind: str, info: dict):
                if kind == "start":  # the run's own totals (a resumed run's saved ones), timing from here
                    bar.reset(task, total=info["steps"], completed=info["start"], info="")
                    console.print(shown(info["threads_chosen"]), soft_wrap=True)
                elif kind == "plan":
                    bar.update(task, total=info["steps"])
                    if info["first"]:
                        console.print(f"time budget {info['budget_s'] / 60:.1f} min: {info['steps']} of "
                                      f"{info['requested_steps']} steps fit ({info['sec_per_step']:.3f} s/step after "
                                      f"{info['at_step']} steps)")
                    else:
                        how = "replayed from the interrupted run" if info["replayed"] else (
                            f"{info['sec_per_step']:.3f} s/step over the last steps")
                        console.print(f"re-planned at step {info['at_step']}: {info['steps']} steps ({how})")

            def report(m: dict):
                bar.update(task, completed=m["step"], total=m["steps_total"],
                           info=f"loss {m['loss']:.4f}  psnr {m['train_psnr']:.2f} dB  {1 / max(m['step_time_s'], 1e-9):.2f} it/s")

            try:
                last = fit(data, out, cfg, resume=resume, on_step=report, device=device, on_event=event)
            except FitInterrupted as e:
                console.print(shown((e.message(), "yellow")), soft_wrap=True)
                raise typer.Exit(130) from None
        if last:
            how = (f"stopped by the time budget at step {last['step']} of {last['steps_total']}"
                   if last.get("stopped_by") == "time_budget" else f"done: step {last['step']} of {last['steps_total']}")
            console.print(shown(f"{how}, loss {last['loss']:.4f}, train PSNR {last['train_psnr']:.2f} dB "
                                f"({last['train_elapsed_s'] / 60:.1f} min of training) -> {out}/model.pt"), soft_wrap=True)
        else:
            console.print(shown(f"nothing to train: the run in {out} already finished -> {out}/model.pt"), soft_wrap=True)
