"""Synthetic scenes -> `Frame` records (JPEG images, exact calibrations, per-image ego poses, depth PNGs),
and the bundled sample set.

Timing: frame k of a scene is at `scene.base_timestamp_ns + k * 100 ms` (10 Hz); each camera fires
`time_offset_ns` later (k * 5 ms in rig order, CAM_FRONT_WIDE at the frame time) and is rendered from the ego
pose at its own timestamp, which is also its `CameraImage.T_world_ego`. All timestamps are multiples of
1000 ns, so nuScenes' µs round trip is exact. Depth: 16-bit PNG of camera-frame z in units of
`depth_scale` metres (default 0.01 m), rounded, clipped to [1, 65535] where there is a surface, 0 = sky.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable, Sequence

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import encode_depth_png, encode_jpeg
from tritool.errors import TritoolError

from .raycast import render_camera
from .rig import DEFAULT_IMAGE_HW, rig_cameras
from .scene import SceneSpec, make_scene

DEFAULT_DEPTH_SCALE = 0.01  # metres per PNG unit: 0.01 m resolution, 655.35 m range
GENERATOR_VERSION = 1

# The bundled sample set: (scene name, seed); HELD_OUT_SCENE is the held-out one (same style, unseen).
# Twelve short scenes rather than a few long ones: at 10 Hz consecutive frames are nearly the same view, so
# held-out quality grows with the number of scenes (measured: 5 x 16 frames -> 12 x 8 frames, ~same bytes,
# +0.25 to +0.35 dB more held-out PSNR over the mean colour at 600 cpu-small steps).
def street_scenes(n: int, seed: int = 0) -> tuple[tuple[str, int], ...]:
    """(name, seed) of n street scenes from `seed` on: scene i is seed + i, named synth-<seed + i> (4 digits at
    least), so sets of other seeds never share a scene or a name with the bundled one (seed 0, 12 scenes)."""
    if n < 1 or seed < 0:
        raise TritoolError(f"a street set needs at least 1 scene and a seed >= 0, got {n} scenes from seed {seed}")
    if seed + n > 2**31:
        raise TritoolError(f"scene seeds must stay below 2^31, got {seed} + {n}")
    return tuple((f"synth-{seed + i:04d}", seed + i) for i in range(n))


SAMPLE_SCENES: tuple[tuple[str, int], ...] = street_scenes(12)
SAMPLE_FRAMES = 8
SAMPLE_JPEG_QUALITY = 90
HELD_OUT_SCENE = "synth-0002"  # the demo's held-out scene; the other eleven train
# The MCAP and Waymo-v2 copies hold one training scene (the size budget is 15 MB for all of sample_data/).
LAYOUT_COPY_SCENE = SAMPLE_SCENES[0][0]
# Waymo camera ids for the synthetic rig: the five Waymo names where the mount matches, 6 and 7 beyond them
# (the Waymo reader names those CAMERA_6 / CAMERA_7).
WAYMO_IDS = {"CAM_FRONT_WIDE": 1, "CAM_FRONT_LEFT": 2, "CAM_FRONT_RIGHT": 3, "CAM_REAR_LEFT": 4,
             "CAM_REAR_RIGHT": 5, "CAM_FRONT_TELE": 6, "CAM_REAR": 7}


def generate_scene(
    seed: int,
    name: str | None = None,
    n_frames: int = SAMPLE_FRAMES,
    image_hw: tuple[int, int] = DEFAULT_IMAGE_HW,
    *,
    cameras: Sequence[str] | None = None,
    jpeg_quality: int = SAMPLE_JPEG_QUALITY,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    with_depth: bool = True,
    spec: SceneSpec | None = None,
    extra: dict | None = None,
    frames: Sequence[int] | None = None,
) -> list[Frame]:
    """Render `n_frames` frames of the scene of `seed` (or of `spec`) into the rig (or the named cameras);
    `frames`: only these frame indices (each keeps its index and timestamp), e.g. a planning set's anchors.

    Returns tritool Frames: cameras in rig order, JPEG bytes, K for `image_hw` (H, W), T_ego_cam,
    T_world_ego at each camera's own timestamp, and the depth PNG in `depth_bytes` (`depth_scale` m/unit).
    `extra` joins the "synthetic" record of every image's extra_json (e.g. a planning scenario label).
    """
    if n_frames < 1:
        raise TritoolError(f"n_frames must be >= 1, got {n_frames}")
    H, W = int(image_hw[0]), int(image_hw[1])
    if H < 2 or W < 2:
        raise TritoolError(f"image size must be at least 2x2, got {H}x{W}")
    scene = spec if spec is not None else make_scene(seed, name)
    name = name or scene.name
    cams = rig_cameras(cameras)
    out = []
    for k in (range(n_frames) if frames is None else frames):
        if not 0 <= k < n_frames:
            raise TritoolError(f"frame {k} is outside the scene's {n_frames} frames")
        ts = scene.frame_timestamp_ns(k)
        images = []
        for cam in cams:
            cts = ts + cam.time_offset_ns
            rgb, depth, K, T_world_ego = render_camera(scene, cam, cts, (H, W))
            meta = {"synthetic": {"seed": int(scene.seed), "scene": name, "generator_version": GENERATOR_VERSION,
                                  **(extra or {})}}
            images.append(
                CameraImage(
                    name=cam.name,
                    timestamp_ns=int(cts),
                    image_bytes=encode_jpeg(rgb, jpeg_quality),
                    image_format="jpeg",
                    width=W,
                    height=H,
                    K=K,
                    T_ego_cam=cam.T_ego_cam,
                    distortion_model="none",
                    T_world_ego=T_world_ego,
                    depth_bytes=encode_depth_png(depth, depth_scale) if with_depth else None,
                    depth_scale=float(depth_scale) if with_depth else 0.0,
                    extra_json=json.dumps(meta, sort_keys=True),
                    source_ref=f"synthetic:{name}:frame={k}:{cam.name}",
                )
            )
        out.append(
            Frame(
                scene=name,
                frame_index=k,
                timestamp_ns=int(ts),
                T_world_ego=scene.trajectory.T_world_ego_at_ns(ts),
                cameras=images,
                source_ref=f"synthetic:{name}:seed={scene.seed}:frame={k}",
            )
        )
    return out


def generate_sample_scenes(
    n_frames: int = SAMPLE_FRAMES,
    image_hw: tuple[int, int] = DEFAULT_IMAGE_HW,
    scenes: Sequence[tuple[str, int]] = SAMPLE_SCENES,
    jpeg_quality: int = SAMPLE_JPEG_QUALITY,
    workers: int | None = 1,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, list[Frame]]:
    """The bundled scenes as {name: frames}; other layouts (MCAP, Waymo v2) can reuse one of them.

    workers > 1 renders scenes in parallel processes (None: one per scene, at most the CPU count); the
    output does not depend on it. progress(done, total) is called after each scene.
    """
    jobs = [(seed, name, n_frames, tuple(image_hw), jpeg_quality) for name, seed in scenes]
    if workers is None:
        workers = min(len(jobs), os.cpu_count() or 1)
    results: list[list[Frame]] = []
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            results.append(_generate_job(job))
            if progress:
                progress(len(results), len(jobs))
        return {job[1]: frames for job, frames in zip(jobs, results)}
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
        for frames in pool.map(_generate_job, jobs):  # in order, so each scene reports as it lands
            results.append(frames)
            if progress:
                progress(len(results), len(jobs))
    return {job[1]: frames for job, frames in zip(jobs, results)}


def _generate_job(job) -> list[Frame]:
    seed, name, n_frames, image_hw, jpeg_quality = job
    return generate_scene(seed, name, n_frames, image_hw, jpeg_quality=jpeg_quality)


_MARKER = ".tritool-synthetic"


def _clear_ours(folder: Path) -> None:
    """Remove a previous sample-set folder, but only one we wrote (it carries our marker file)."""
    if not folder.exists():
        return
    if not (folder / _MARKER).exists():
        if any(folder.iterdir()):
            raise TritoolError("folder exists and was not written by `tritool sample-data`; refusing to overwrite", folder)
        return
    shutil.rmtree(folder)


def write_sample_data(
    out_dir: str | Path,
    n_frames: int = SAMPLE_FRAMES,
    image_hw: tuple[int, int] = DEFAULT_IMAGE_HW,
    scenes: Sequence[tuple[str, int]] = SAMPLE_SCENES,
    jpeg_quality: int = SAMPLE_JPEG_QUALITY,
    frames_by_scene: dict[str, list[Frame]] | None = None,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Write the sample set's nuScenes copy to `<out_dir>/nuscenes/` (byte-identical on every run).

    Returns a summary: {"nuscenes": {path, scenes, frames, images, files, bytes}, "held_out_scene": ...}.
    Pass `frames_by_scene` to reuse frames already generated (e.g. for further layouts); `workers` as in
    `generate_sample_scenes` (default: one process per scene, at most the CPU count).
    """
    from .nuscenes_writer import write_nuscenes

    out_dir = Path(out_dir)
    if frames_by_scene is None:
        frames_by_scene = generate_sample_scenes(n_frames, image_hw, scenes, jpeg_quality, workers, progress)
    nus = out_dir / "nuscenes"
    _clear_ours(nus)
    info = write_nuscenes(frames_by_scene, nus)
    (nus / _MARKER).write_text(json.dumps({"generator_version": GENERATOR_VERSION,
                                           "scenes": [list(s) for s in scenes]}, sort_keys=True) + "\n")
    files = sorted(p for p in nus.rglob("*") if p.is_file())
    layouts = {}
    if LAYOUT_COPY_SCENE in frames_by_scene:
        layouts = _write_layout_copies(out_dir, frames_by_scene[LAYOUT_COPY_SCENE])
    return {
        "nuscenes": {
            "path": str(nus),
            "scenes": sorted(frames_by_scene),
            "frames": sum(len(v) for v in frames_by_scene.values()),
            "images": info["images"],
            "files": len(files),
            "bytes": sum(p.stat().st_size for p in files),
        },
        **layouts,
        "held_out_scene": HELD_OUT_SCENE if HELD_OUT_SCENE in frames_by_scene else sorted(frames_by_scene)[-1],
        "image_hw": [int(image_hw[0]), int(image_hw[1])],
    }


def _write_layout_copies(out_dir: Path, frames: list[Frame]) -> dict:
    """The same scene as an MCAP log (Foxglove protobuf) and as a Waymo v2 Parquet layout (no depth)."""
    import dataclasses

    from tritool.data.sources.mcap.write import write_mcap
    from .write_waymo_v2 import write_waymo_v2

    plain = [dataclasses.replace(f, cameras=[dataclasses.replace(c, depth_bytes=None, depth_scale=0.0)
                                             for c in f.cameras]) for f in frames]
    out = {}
    mdir = out_dir / "mcap"
    _clear_ours(mdir)
    mdir.mkdir(parents=True, exist_ok=True)
    mpath = write_mcap(plain, mdir / f"{frames[0].scene}.mcap", encoding="protobuf")
    (mdir / _MARKER).write_text(json.dumps({"generator_version": GENERATOR_VERSION}, sort_keys=True) + "\n")
    out["mcap"] = {"path": str(mpath), "bytes": Path(mpath).stat().st_size}
    wdir = out_dir / "waymo_v2"
    _clear_ours(wdir)
    write_waymo_v2(plain, wdir, camera_ids=WAYMO_IDS)
    (wdir / _MARKER).write_text(json.dumps({"generator_version": GENERATOR_VERSION, "camera_ids": WAYMO_IDS},
                                           sort_keys=True) + "\n")
    out["waymo_v2"] = {"path": str(wdir), "bytes": sum(p.stat().st_size for p in wdir.rglob("*") if p.is_file())}
    return out
