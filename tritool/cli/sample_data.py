"""`tritool sample-data <set> --out DIR`: synthetic data, one sub-command per set.

    street          the bundled street set in every layout (nuScenes, MCAP, Waymo v2; deterministic), or
                    --scenes N --seed S of it; what `tritool sample-data --out DIR` writes with no sub-command
    planning        the planning scenes of `tritool bench policy`, on demand (not bundled)
    physical-ai-av  two clips in NVIDIA PhysicalAI-AV's layout (f-theta, H.264), on demand (not bundled)
    dgp             synthetic scenes with a ray-cast LiDAR as a DGP SceneDataset, on demand (not bundled)

The older spelling `tritool sample-data --scenario NAME [options]` still works, with a one-line note.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tritool.cli.common import console, progress, shown, user_errors
from tritool.cli.values import parse_hw
from tritool.errors import TritoolError

sample_app = typer.Typer(help="Synthetic data: the bundled street set, planning scenes, PhysicalAI-AV clips, DGP "
                              "scenes.", invoke_without_command=True)

SETS = ("street", "planning", "physical-ai-av", "dgp")


def _out():
    return typer.Option(Path("sample_data"), "--out", "-o", help="Folder to (re)write.")


def _seed(help: str):
    return typer.Option(0, help=help)


def _workers():
    return typer.Option(None, help="Processes rendering scenes (default: CPU count).")


def _cameras(cams: str):
    from tritool.synthetic import CAMERA_NAMES, FRONT_CAMERAS

    if cams not in ("front", "all"):
        raise TritoolError(f"--cams must be front or all, got {cams!r}")
    return FRONT_CAMERAS if cams == "front" else CAMERA_NAMES


@sample_app.command("street")
def street_cmd(
    out: Path = _out(),
    scenes: int = typer.Option(12, help="Number of street scenes (12: the bundled set)."),
    seed: int = _seed("Seed of the first scene (scene i is seed + i, named synth-<seed + i>; 0 with 12 scenes is "
                      "the bundled set)."),
    frames: Optional[int] = typer.Option(None, help="Frames per scene at 10 Hz (default 8)."),
    image_size: Optional[str] = typer.Option(None, help="Rendered image size HxW (default 160x256)."),
    workers: Optional[int] = _workers(),
):
    """Ray-cast the procedural street scenes into the 7-camera rig (nuScenes, MCAP, Waymo v2 layouts)."""
    with user_errors():
        _street(out, scenes, seed, frames, image_size, workers)


def _street(out: Path, scenes: int, seed: int, frames: int | None, image_size: str | None, workers: int | None):
    from tritool.synthetic import DEFAULT_IMAGE_HW, SAMPLE_FRAMES, street_scenes, write_sample_data

    if frames is not None and frames < 1:
        raise TritoolError(f"--frames must be 1 or more, got {frames}")
    street = street_scenes(scenes, seed)
    with progress() as bar:
        task = bar.add_task("render", total=len(street), info="")
        summary = write_sample_data(out, n_frames=frames or SAMPLE_FRAMES,
                                    image_hw=parse_hw(image_size) if image_size else DEFAULT_IMAGE_HW,
                                    scenes=street, workers=workers,
                                    progress=lambda done, total: bar.update(task, completed=done))
    console.print(shown(summary if isinstance(summary, str) else f"wrote sample data to {out}: {summary}"),
                  soft_wrap=True)


@sample_app.command("planning")
def planning_cmd(
    out: Path = _out(),
    scenes: int = typer.Option(120, help="Number of scenes (the five scenarios in turn)."),
    seed: int = _seed("Seed of the set (same seed and options, same bytes)."),
    frames: int = typer.Option(71, help="Frames per scene at 10 Hz (>= 61: 1 s past + 5 s future); frames 10 .. "
                                        "frames-51 are the anchors."),
    image_size: str = typer.Option("48x72", help="Rendered image size HxW."),
    cams: str = typer.Option("front", help="front (the 4 front-facing cameras) or all (7)."),
    depth: bool = typer.Option(False, help="Also write ground-truth depth PNGs."),
    anchor_stride: int = typer.Option(1, help="Every n-th anchor frame is an anchor (1: all of 10 .. frames-51)."),
    render: str = typer.Option("all", help="all (images for every frame) or anchors (images for the anchor frames "
                                           "only; every frame keeps its ego pose in scenarios.json)."),
    workers: Optional[int] = _workers(),
):
    """Cruise / curve / lead-brake / obstacle scenes for the policy benchmark (nuScenes layout + scenarios.json)."""
    with user_errors():
        _planning(out, scenes, seed, frames, image_size, cams, depth, anchor_stride, render, workers)


def _planning(out, scenes, seed, frames, image_size, cams, depth, anchor_stride, render, workers):
    from tritool.synthetic.planning import PlanningDataConfig, write_planning_data

    cfg = PlanningDataConfig(scenes=scenes, seed=seed, frames=frames, image_hw=parse_hw(image_size),
                             cameras=_cameras(cams), depth=depth, anchor_stride=anchor_stride, render=render)
    with progress() as bar:
        task = bar.add_task("render", total=scenes, info="")
        summary = write_planning_data(out, cfg, workers=workers,
                                      progress=lambda done, total: bar.update(task, completed=done))
    console.print(shown(f"wrote {summary['scenes']} planning scenes ({summary['images']} images, "
                        f"{summary['images_per_s']:.0f} images/s rendered) to {summary['path']}; labels in "
                        f"{summary['scenarios_json']}; scenarios {summary['scenario_counts']}"), soft_wrap=True)


@sample_app.command("physical-ai-av")
def physical_ai_av_cmd(out: Path = _out(), seed: int = _seed("Seed of the set (same seed, same bytes).")):
    """2 clips of 1 s, 7 f-theta cameras at 72x128, 30 fps H.264, in PhysicalAI-AV's layout."""
    with user_errors():
        _physical_ai_av(out, seed)


def _physical_ai_av(out: Path, seed: int):
    from tritool.synthetic.write_physical_ai_av import write_physical_ai_av_sample

    summary = write_physical_ai_av_sample(out, seed)
    console.print(shown(f"wrote {len(summary['clips'])} PhysicalAI-AV clips ({len(summary['cameras'])} "
                        f"cameras, {summary['bytes'] / 1e6:.1f} MB) to {summary['path']}"), soft_wrap=True)


@sample_app.command("dgp")
def dgp_cmd(
    out: Path = _out(),
    scenes: int = typer.Option(2, help="Number of scenes (the last is the val split)."),
    seed: int = _seed("Seed of the set (same seed and options, same bytes)."),
    frames: int = typer.Option(3, help="Frames per scene."),
    image_size: str = typer.Option("160x256", help="Rendered image size HxW."),
    cams: str = typer.Option("all", help="front (the 4 front-facing cameras) or all (7)."),
):
    """Synthetic scenes with a ray-cast LiDAR as a DGP SceneDataset."""
    with user_errors():
        _dgp(out, scenes, seed, frames, image_size, cams)


def _dgp(out: Path, scenes: int, seed: int, frames: int, image_size: str, cams: str):
    from tritool.synthetic.write_dgp import write_dgp_sample

    for name, value in (("--scenes", scenes), ("--frames", frames)):
        if value < 1:
            raise TritoolError(f"{name} must be 1 or more, got {value}")
    cameras = _cameras(cams)
    with progress() as bar:
        bar.add_task("render", total=None, info="")
        summary = write_dgp_sample(out, scenes, frames, parse_hw(image_size), cameras, seed)
    console.print(shown(f"wrote {len(summary['scenes'])} DGP scenes ({summary['samples']} samples, "
                        f"{summary['images']} images, LiDAR) to {summary['path']}"), soft_wrap=True)


@sample_app.callback()
def sample_data_cmd(
    ctx: typer.Context,
    out: Path = _out(),
    scenario: Optional[str] = typer.Option(None, hidden=True, help="The older spelling of the sub-command."),
    scenes: Optional[int] = typer.Option(None, help="street: number of scenes (default 12, the bundled set)."),
    seed: int = _seed("street: seed of the first scene (scene i is seed + i)."),
    frames: Optional[int] = typer.Option(None, help="street: frames per scene at 10 Hz (default 8)."),
    image_size: Optional[str] = typer.Option(None, help="street: rendered image size HxW (default 160x256)."),
    cams: Optional[str] = typer.Option(None, hidden=True),
    depth: bool = typer.Option(False, hidden=True),
    anchor_stride: int = typer.Option(1, hidden=True),
    render: str = typer.Option("all", hidden=True),
    workers: Optional[int] = _workers(),
):
    """Synthetic data. With no sub-command: the street set (`street`), as the bundled sample_data/ was made."""
    if ctx.invoked_subcommand is not None:
        return
    with user_errors():
        name = "street" if scenario in (None, "sample") else scenario
        if name not in SETS:
            raise TritoolError(f"--scenario must be sample, planning, physical-ai-av or dgp, got {scenario!r}")
        if scenario is not None:
            console.print(shown((f"note: --scenario is deprecated; use `tritool sample-data {name}`", "yellow")),
                          soft_wrap=True)
        if name == "street":
            _street(out, 12 if scenes is None else scenes, seed, frames, image_size, workers)
        elif name == "physical-ai-av":
            _physical_ai_av(out, seed)
        elif name == "dgp":
            _dgp(out, 2 if scenes is None else scenes, seed, 3 if frames is None else frames, image_size or "160x256",
                 cams or "all")
        else:
            _planning(out, scenes or 120, seed, frames or 71, image_size or "48x72", cams or "front", depth,
                      anchor_stride, render, workers)
