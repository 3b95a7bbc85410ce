"""`tritool sample-data --out DIR`: regenerate the bundled synthetic rig (deterministic);
`--scenario planning`: the planning scenes of `tritool bench policy`, on demand (not bundled);
`--scenario physical-ai-av`: two clips in NVIDIA PhysicalAI-AV's layout (f-theta, H.264), on demand (not bundled);
`--scenario dgp`: synthetic scenes with a ray-cast LiDAR as a DGP SceneDataset, on demand (not bundled)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tritool.cli.common import console, progress, shown, user_errors
from tritool.cli.values import parse_hw


def sample_data_cmd(
    out: Path = typer.Option(Path("sample_data"), "--out", "-o", help="Folder to (re)write."),
    scenario: str = typer.Option("sample", help="sample: the bundled 12-scene set in every layout; planning: "
                                                "cruise / curve / lead-brake / obstacle scenes for the policy benchmark; "
                                                "physical-ai-av: 2 clips of 1 s, 7 f-theta cameras at 72x128, 30 fps "
                                                "H.264, in PhysicalAI-AV's layout (--seed applies); "
                                                "dgp: scenes with a ray-cast LiDAR as a DGP SceneDataset."),
    scenes: Optional[int] = typer.Option(None, help="sample: number of street scenes (default 12, the bundled "
                                                    "set); planning: number of scenes (the five scenarios in turn; "
                                                    "default 120); dgp: default 2 (the last is the val split)."),
    seed: int = typer.Option(0, help="sample: seed of the first street scene (scene i is seed + i, named "
                                     "synth-<seed + i>; 0 with 12 scenes is the bundled set); planning, dgp, "
                                     "physical-ai-av: seed of the set (same seed and options, same bytes)."),
    frames: Optional[int] = typer.Option(None, help="sample: frames per street scene at 10 Hz (default 8); "
                                                    "planning: frames per scene at 10 Hz (>= 61: 1 s past + 5 s "
                                                    "future; default 71); frames 10 .. frames-51 are the anchors. "
                                                    "dgp: default 3."),
    image_size: Optional[str] = typer.Option(None, help="sample: rendered image size HxW (default 160x256); "
                                                        "planning: rendered image size HxW (default 48x72); dgp: "
                                                        "default 160x256."),
    cams: Optional[str] = typer.Option(None, help="front (the 4 front-facing cameras) or all (7); default: front "
                                                  "for planning, all for dgp."),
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
            from tritool.synthetic import DEFAULT_IMAGE_HW, SAMPLE_FRAMES, street_scenes, write_sample_data

            if frames is not None and frames < 1:
                raise TritoolError(f"--frames must be 1 or more, got {frames}")
            street = street_scenes(12 if scenes is None else scenes, seed)
            with progress() as bar:
                task = bar.add_task("render", total=len(street), info="")
                summary = write_sample_data(out, n_frames=frames or SAMPLE_FRAMES,
                                            image_hw=parse_hw(image_size) if image_size else DEFAULT_IMAGE_HW,
                                            scenes=street, workers=workers,
                                            progress=lambda done, total: bar.update(task, completed=done))
            console.print(shown(summary if isinstance(summary, str) else f"wrote sample data to {out}: {summary}"),
                          soft_wrap=True)
            return
        if scenario == "physical-ai-av":
            from tritool.synthetic.write_physical_ai_av import write_physical_ai_av_sample

            summary = write_physical_ai_av_sample(out, seed)
            console.print(shown(f"wrote {len(summary['clips'])} PhysicalAI-AV clips ({len(summary['cameras'])} "
                                f"cameras, {summary['bytes'] / 1e6:.1f} MB) to {summary['path']}"), soft_wrap=True)
            return
        if scenario not in ("planning", "dgp"):
            raise TritoolError(f"--scenario must be sample, planning, physical-ai-av or dgp, got {scenario!r}")
        from tritool.synthetic import CAMERA_NAMES, FRONT_CAMERAS
        from tritool.synthetic.planning import PlanningDataConfig, write_planning_data

        cams = cams or ("all" if scenario == "dgp" else "front")
        if cams not in ("front", "all"):
            raise TritoolError(f"--cams must be front or all, got {cams!r}")
        if scenario == "dgp":
            from tritool.synthetic.write_dgp import write_dgp_sample

            for name, value in (("--scenes", scenes), ("--frames", frames)):
                if value is not None and value < 1:
                    raise TritoolError(f"{name} must be 1 or more, got {value}")
            with progress() as bar:
                bar.add_task("render", total=None, info="")
                summary = write_dgp_sample(out, scenes or 2, frames or 3, parse_hw(image_size or "160x256"),
                                           FRONT_CAMERAS if cams == "front" else CAMERA_NAMES, seed)
            console.print(shown(f"wrote {len(summary['scenes'])} DGP scenes ({summary['samples']} samples, "
                                f"{summary['images']} images, LiDAR) to {summary['path']}"), soft_wrap=True)
            return
        scenes, frames, image_size = scenes or 120, frames or 71, image_size or "48x72"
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
