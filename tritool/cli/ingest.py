"""`tritool ingest` and `tritool merge-manifests`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tritool.cli.common import console, progress, shown, user_errors
from tritool.cli.values import max_image_pixels_option, parse_part, split_list


def ingest_cmd(
    source: Path = typer.Argument(..., help="Source folder or file (nuScenes root, MCAP file/folder, Waymo folder, "
                                            "PhysicalAI-AV root, DGP dataset folder or JSON)."),
    format: str = typer.Option("auto", "--format", "-f", help="auto | nuscenes | mcap | waymo-v1 | waymo-v2 | "
                               "physical-ai-av | dgp "
                               "(the registry: tritool.data.sources.FORMATS)"),
    out: Path = typer.Option(..., "--out", "-o", help="Shards directory to create or resume."),
    workers: int = typer.Option(1, help="Units (scenes/files) ingested in parallel processes."),
    part: str = typer.Option("1/1", help="K/N: ingest only the K-th of N disjoint slices (one per machine)."),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Skip unusable frames, count and report them."),
    scenes: Optional[str] = typer.Option(None, help="Comma-separated scene names to ingest (default all)."),
    cameras: Optional[str] = typer.Option(None, help="Comma-separated camera names to keep (default all)."),
    sweeps: bool = typer.Option(False, help="nuScenes: also use non-keyframe images (grouped by time)."),
    version: Optional[str] = typer.Option(None, help="nuScenes: version folder (default: the only one)."),
    lidar_depth: Optional[bool] = typer.Option(None, "--lidar-depth/--no-lidar-depth",
                                               help="nuScenes, DGP: LiDAR sweeps projected into each camera as its "
                                                    "depth labels (default: off for nuScenes, on for DGP)."),
    val_scenes: Optional[str] = typer.Option(None, help="Comma-separated scenes for the held-out split."),
    val_fraction: float = typer.Option(0.2, help="Fraction of scenes held out when --val-scenes is not given."),
    max_shard_mb: float = typer.Option(512.0, help="Shard size limit (MB)."),
    camera_map: Optional[str] = typer.Option(None, help="MCAP: topic=NAME,... to override camera naming."),
    vehicle_frame: Optional[str] = typer.Option(
        None, help="MCAP: vehicle frame id (default: base_link if in the TF tree, else the cameras' deepest common "
                   "ancestor below map/world/odom)."),
    tolerance_ms: Optional[float] = typer.Option(None, help="MCAP: max spread of camera stamps in one frame; "
                                                 "PhysicalAI-AV: max distance of a camera's frame from the frame time "
                                                 "(default 20)."),
    rate: Optional[float] = typer.Option(None, help="PhysicalAI-AV: frames per second taken from the videos "
                                         "(default 10)."),
    max_chunk_mb: Optional[float] = typer.Option(None, help="MCAP: most decompressed chunk data held at once "
                                                 "(default 256 MB); larger chunks are refused."),
    max_image_pixels: int = max_image_pixels_option("Images (and depth PNGs) with more pixels are refused."),
    source_option: Optional[list[str]] = typer.Option(
        None, "--source-option", "-O", help="NAME=VALUE: any option of the format's options class (README: formats), "
                                           "e.g. -O anchor_camera=CAM_FRONT_WIDE; repeat for several."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo units that --out holds from other inputs or "
                                   "options (default: refuse, naming the option that differs)."),
    engine: str = typer.Option("local", help="local (this machine, --workers processes) | ray (one Ray task per "
                               "unit; needs pip install 'tritool[ray]')."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="--engine ray: auto (the cluster this "
                                              "node joined), ray://HOST:10001, or none (a local cluster)."),
    cpus_per_unit: float = typer.Option(1.0, "--cpus-per-unit", help="--engine ray: CPUs reserved per unit."),
):
    """Multi-camera logs -> sharded Arrow files + manifest (resumable; safe to kill)."""
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.data.sources import open_source
    from tritool.errors import TritoolError

    with user_errors():
        # option name -> (value, the flag that gave it): only what the user gave; the format's options
        # dataclass checks each and refuses a flag it does not have (open_source)
        given = {name: (value, flag) for name, value, flag in [
            ("scenes", split_list(scenes), "--scenes"), ("cameras", split_list(cameras), "--cameras"),
            ("sweeps", sweeps or None, "--sweeps"), ("version", version, "--version"),
            ("lidar_depth", lidar_depth, "--lidar-depth" if lidar_depth else "--no-lidar-depth"),
            ("camera_map", camera_map, "--camera-map"), ("vehicle_frame", vehicle_frame, "--vehicle-frame"),
            ("sync_tolerance_ms", tolerance_ms, "--tolerance-ms"), ("max_chunk_mb", max_chunk_mb, "--max-chunk-mb"),
            ("rate_hz", rate, "--rate"),
        ] if value is not None}
        for kv in source_option or []:
            name, sep, value = kv.partition("=")
            if not sep or not name.strip():
                raise TritoolError(f"--source-option must look like NAME=VALUE, got {kv!r}")
            given[name.strip()] = (value, f"--source-option {name.strip()}")
        src = open_source(source, format, {k: v for k, (v, _) in given.items()},
                          given_as={k: flag for k, (_, flag) in given.items()})
        if format == "auto":
            console.print(shown("detected layout: ", (src.format, "bold"), f" ({source})"), soft_wrap=True)
        opts = IngestOptions(
            workers=workers,
            part=parse_part(part),
            skip_bad=skip_bad,
            max_shard_bytes=int(max_shard_mb * 1024 * 1024),
            val_fraction=val_fraction,
            val_scenes=split_list(val_scenes),
            max_image_pixels=max_image_pixels,
            overwrite=overwrite,
            engine=engine,
            ray_address=ray_address,
            cpus_per_unit=cpus_per_unit,
        )
        with progress() as bar:
            task = bar.add_task("ingest", total=None, info="")

            ran = {}

            def report(unit: str, done: int, total: int):
                ran["units"] = total
                bar.update(task, completed=done, total=total, info="" if unit == "skip" else unit)
                if unit == "skip" and done:
                    console.print(f"resuming: {done} of {total} units already done")

            manifest = ingest(src, out, opts, report)
        t = manifest["totals"]
        earlier = len(manifest["units"]) - ran.get("units", len(manifest["units"]))
        if earlier > 0:
            console.print(shown(f"the manifest also lists {earlier} finished unit(s) that earlier runs left in {out} "
                                "(another --part or --scenes; still valid)"), soft_wrap=True)
        console.print(shown(
            f"wrote {t['frames']} frames in {t['shards']} shards ({t['bytes'] / 1e6:.1f} MB), "
            f"{len(manifest['scenes'])} scenes, cameras {[c['name'] for c in manifest['rig']]} -> {out}"
        ), soft_wrap=True)
        if manifest["skipped"]:
            console.print(f"[yellow]skipped {len(manifest['skipped'])} bad records[/] (listed in manifest.json):")
            for s in manifest["skipped"][:10]:
                console.print(shown(f"  {s['where']}: {s['reason']}"), soft_wrap=True)


def merge_cmd(
    dirs: list[Path] = typer.Argument(..., help="Shards directories made with --part K/N."),
    out: Path = typer.Option(..., "--out", "-o", help="Where the merged manifest goes."),
    val_scenes: Optional[str] = typer.Option(None),
    val_fraction: float = typer.Option(0.2),
):
    """Join the manifests of --part runs into one dataset (shards stay where they are)."""
    import shlex
    import sys

    from tritool.jobs.ingest import merge_manifests

    with user_errors():
        m = merge_manifests(dirs, out, shlex.join(["tritool", *sys.argv[1:]]), val_fraction, split_list(val_scenes))
        kept = m["source"]["kept_from_earlier_merge"]
        console.print(shown(f"merged {len(dirs)} manifests", f" and kept {', '.join(kept)} of the earlier merge" if kept
                            else "", f": {m['totals']['frames']} frames, {len(m['scenes'])} scenes -> ", out),
                      soft_wrap=True)
