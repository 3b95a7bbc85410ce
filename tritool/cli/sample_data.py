"""`tritool sample-data --out DIR`: regenerate the bundled synthetic rig (deterministic);
`--scenario planning`: the planning scenes of `tritool bench policy`, on demand (not bundled)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tritool.cli.common import console, progress, shown, user_errors


def sample_data_cmd(
    out: Path = typer.Option(Path("sample_data"), "--out", "-o", help="Folder to (re)write."),
    scenario: str = typer.Option("sample", help="sample: the bundled 12-scene set in every layout; planning: "
                                                "cruise / curve / lead-brake / obstacle scenes for the policy benchmark."),
    scenes: int = typer.Option(120, help="planning: number of scenes (the five scenarios in turn)."),
    seed: int = typer.Option(0, help="planning: seed of the set (same seed and options, same bytes)."),
    frames: int = typer.Option(71, help="planning: frames per scene at 10 Hz (>= 61: 1 s past + 5 s future); "
                                        "frames 10 .. frames-51 are the anchors."),
    image_size: str = typer.Option("48x72", help="planning: rendered image size HxW."),
    cams: str = typer.Option("front", help="planning: front (the 4 front-facing cameras) or all (7)."),
    depth: bool = typer.Option(False, help="planning: also write ground-truth depth PNGs."),
    anchor_stride: int = typer.Option(1, help="planning: every n-th anchor frame is an anchor (1: all of 10 .. "
                                              "frames-51)."),
    render: str = typer.Option("all", help="planning: all (images for every frame) or anchors (images for the anchor "
                                           "frames only; every frame keeps its ego pose in scenarios.json)."),
    workers: Optional[int] = typer.Option(None, help="Processes rendering scenes (default: CPU count)."),
):
    """Ray-cast the procedural street scene into the 7-camera rig (nuScenes, MCAP, Waymo v2 layouts), or the
    planning scenes (nuScenes layout + scenarios.json)."""
    from tritool.errors import TritoolError

    with user_errors():
        if scenario == "sample":
            from tritool.data.synthetic import write_sample_data

            summary = write_sample_data(out, workers=workers)
            console.print(shown(summary if isinstance(summary, str) else f"wrote sample data to {out}: {summary}"),
                          soft_wrap=True)
            return
        if scenario != "planning":
            raise TritoolError(f"--scenario must be sample or planning, got {scenario!r}")
        from tritool.data.dataset import parse_hw
        from tritool.data.synthetic import CAMERA_NAMES, FRONT_CAMERAS
        from tritool.data.synthetic.planning import PlanningDataConfig, write_planning_data

        if cams not in ("front", "all"):
            raise TritoolError(f"--cams must be front or all, got {cams!r}")
        cfg = PlanningDataConfig(scenes=scenes, seed=seed, frames=frames, image_hw=parse_hw(image_size),
                                 cameras=FRONT_CAMERAS if cams == "front" else CAMERA_NAMES, depth=depth,
                                 anchor_stride=anchor_stride, render=render)
        with progress() as bar:
            task = bar.add_task("render", total=scenes, info="")
            summary = write_planning_data(out, cfg, workers=workers,
                                          progress=lambda done, total: bar.update(task, completed=done))
        console.print(shown(f"wrote {summary['scenes']} planning scenes ({summary['images']} images, "
                      f"{summary['images_per_s']:.0f} images/s rendered) to {summary['path']}; labels in "
                      f"{summary['scenarios_json']}; scenarios {summary['scenario_counts']}"), soft_wrap=True)
