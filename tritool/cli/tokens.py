"""`tritool tokens-info` and `tritool export-tokens`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from tritool.cli.common import console, out, progress, shown, user_errors
from tritool.cli.values import max_image_pixels_option, no_verify_option, parse_ints, parse_part


def tokens_info_cmd(
    patch: str = typer.Option("8,8,8", help="p_x,p_y,p_z"),
    halfplane: bool = typer.Option(False, "--halfplane", help="Drop the x<0 half of P_xy and P_xz (front cameras)."),
    cams: int = typer.Option(4, help="Cameras per timestep (for tokens per image and the patch baseline)."),
    grid: str = typer.Option("96,96,48", help="S_x,S_y,S_z (the paper's grid by default)."),
):
    """Token budget of a triplane: per plane, per timestep, per image, against 160 patch tokens per image."""
    from tritool.tokens.budget import token_budget

    with user_errors():
        g, p = parse_ints(grid, 3, "--grid", "S_x,S_y,S_z"), parse_ints(patch, 3, "--patch", "p_x,p_y,p_z")
        b = token_budget(g, p, halfplane, cams)
        t = Table(title=f"grid {','.join(map(str, g))}, patch {','.join(map(str, p))}"
                        f"{', halfplane' if halfplane else ''}, {cams} cameras")
        t.add_column("")
        t.add_column("tokens", justify="right")
        for p, n in b["per_plane"].items():
            t.add_row(f"P_{p}", str(n))
        t.add_row("per timestep", str(b["per_timestep"]), style="bold")
        t.add_row("per image", f"{b['per_image']:g}")
        t.add_row("patch baseline per timestep", f"{b['baseline_per_timestep']} ({b['baseline_per_image']}/image)")
        t.add_row("fewer than baseline", f"{100 * b['fewer_than_baseline']:.1f}%")
        out.print(t)


def export_cmd(
    run_dir: Path = typer.Argument(..., help="Run directory from tritool fit."),
    data: Path = typer.Option(..., "--data", help="Shards directory."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Token shards directory."),
    patch: str = typer.Option("8,8,8", help="p_x,p_y,p_z (chosen at export time; no retraining)."),
    halfplane: bool = typer.Option(False, "--halfplane"),
    mode: str = typer.Option("continuous", help="continuous (patch features) | discrete (FSQ indices)."),
    dtype: str = typer.Option("float16", help="continuous values: float16 | float32."),
    cams: str = typer.Option("all", help="Cameras fed to the encoder: a count, all, or names."),
    split: str = typer.Option("all", help="all | train | val."),
    past_s: float = typer.Option(1.0, help="Seconds of past ego trajectory per row."),
    future_s: float = typer.Option(5.0, help="Seconds of future ego trajectory per row."),
    traj_rate: float = typer.Option(10.0, "--traj-rate", help="Trajectory waypoints per second (HZ), at exact "
                                    "times t0 + k/HZ, the ego pose interpolated between frames."),
    traj_tolerance_ms: Optional[float] = typer.Option(
        None, "--traj-tolerance-ms", help="Longest gap between frames that a waypoint is interpolated across "
        "(default: 2.5x each scene's median frame interval); beyond it the waypoint is invalid."),
    workers: int = typer.Option(1, help="Processes (with --engine ray: Ray actors), one scene each."),
    loader_workers: Optional[int] = typer.Option(None, "--loader-workers", help="DataLoader processes decoding "
                                                 "frames inside each (default: min(4, cores - 1); 0 with --workers > 1)."),
    max_image_pixels: int = max_image_pixels_option(),
    part: str = typer.Option("1/1", help="K/N slice of the scenes (one per machine)."),
    device: str = typer.Option("cpu"),
    no_verify: bool = no_verify_option(),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo scenes that --out holds from another checkpoint, "
                                   "data or options (default: refuse, naming the option that differs)."),
    engine: str = typer.Option("local", help="local (this machine's processes) | ray (a pool of --workers Ray "
                               "actors, each loading the checkpoint once; needs pip install 'tritool[ray]')."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="--engine ray: auto (the cluster this "
                                              "node joined), ray://HOST:10001, or none (a local cluster)."),
    gpus_per_actor: float = typer.Option(0.0, "--gpus-per-actor", help="--engine ray: GPUs per actor "
                                         "(with --device cuda)."),
):
    """Encode every frame into a triplane and write token shards + tokens_manifest.json."""
    from tritool.jobs.export_tokens import ExportOptions, export_tokens

    with user_errors():
        if engine == "ray":
            from tritool.jobs.ray_units import require_absolute

            require_absolute(ray_address, RUN=run_dir, **{"--data": data, "--out": out_dir})
        opts = ExportOptions(patch=parse_ints(patch, 3, "--patch", "p_x,p_y,p_z"), halfplane=halfplane, mode=mode,
                             dtype=dtype, cams=cams,
                             split=split, past_s=past_s, future_s=future_s, traj_rate_hz=traj_rate,
                             traj_tolerance_ms=traj_tolerance_ms, workers=workers, part=parse_part(part),
                             device=device, verify=not no_verify, overwrite=overwrite,
                             loader_workers=loader_workers, max_image_pixels=max_image_pixels, engine=engine,
                             ray_address=ray_address, gpus_per_actor=gpus_per_actor)
        with progress() as bar:
            task = bar.add_task("export", total=None, info="")
            m = export_tokens(run_dir, data, out_dir, opts,
                              lambda u, d, t: bar.update(task, completed=d, total=t, info="" if u == "skip" else u))
        console.print(shown(f"wrote {m['totals']['frames']} frames x {m['totals']['tokens_per_frame']} tokens ({mode}, "
                            f"patch {patch}{', halfplane' if halfplane else ''}) in {m['totals']['shards']} shards -> ",
                            out_dir), soft_wrap=True)
