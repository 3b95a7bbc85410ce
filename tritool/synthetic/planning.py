"""The planning set on demand: `tritool sample-data planning --out DIR` (never committed).

    DIR/nuscenes/        the scenes in the nuScenes v1.0 layout (`tritool ingest DIR/nuscenes --out SHARDS`);
                         each scene's description names its scenario
    DIR/scenarios.json   {"config": the options, "scenes": [{name, scenario, group, seed, anchor_frames,
                         rendered_frames, params, frames, objects, ...}]}

Scene i of a set is `make_planning_scene(seed, i, scenario_of(i))` (the five scenarios in turn), so the set is
a pure function of its config; scenarios.json is written last, so a set without it is unfinished.

Only some frames need images: `render="anchors"` renders the anchor frames alone (every `anchor_stride`-th of
`scenarios.anchor_frames`), the frames a policy is asked at and an autoencoder can train on, so the same render
time buys many more scenes. Every scene still records the ego pose at every frame (`frames`: timestamp_ns and
T_world_ego, row-major 4x4, world <- ego: trajectories need the 5 s after each anchor) and the pose of each
decisive object (`objects`: role lead / obstacle, kind, size (length, width, height) and [x, y, yaw] in the
world at every frame; `scenarios.decisive_objects`), the ground truth a collision check reads.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from tritool.atomic import write_json_atomic
from tritool.errors import TritoolError
from tritool.tokens.trajectory import sample_trajectory

from .generate import _MARKER, GENERATOR_VERSION, SAMPLE_JPEG_QUALITY, _clear_ours, generate_scene
from .rig import FRONT_CAMERAS, rig_cameras
from .scenarios import (FUTURE_STEPS, PAST_STEPS, PLANNING_FRAMES, PLANNING_SCENARIOS, decisive_objects,
                        make_planning_scene, maneuver_group, scenario_of)

SCENARIOS_JSON = "scenarios.json"
PLANNING_FORMAT = "tritool-planning-scenes"
PLANNING_VERSION = 3  # 2: no traffic in the other lanes; 3: manoeuvres after the last anchor, poses + objects recorded
RENDER_MODES = ("all", "anchors")


@dataclass
class PlanningDataConfig:
    scenes: int = 120
    seed: int = 0
    frames: int = PLANNING_FRAMES
    image_hw: tuple[int, int] = (48, 72)  # small: rendering is most of the set's cost (~15 ms a 48x72 image)
    cameras: tuple[str, ...] = FRONT_CAMERAS  # the paper's driving setup: the 4 front-facing cameras
    depth: bool = False
    jpeg_quality: int = SAMPLE_JPEG_QUALITY
    anchor_stride: int = 1  # anchors: every anchor_stride-th of scenarios.anchor_frames (1: all, 10: 10 and 20)
    render: str = "all"  # all: every frame gets images; anchors: only the anchor frames

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["image_hw"], d["cameras"] = list(self.image_hw), list(self.cameras)
        return {**d, "generator_version": GENERATOR_VERSION, "planning_version": PLANNING_VERSION,
                "past_steps": PAST_STEPS, "future_steps": FUTURE_STEPS}

    def check(self) -> None:
        if self.scenes < 1:
            raise TritoolError(f"--scenes must be >= 1, got {self.scenes}")
        if self.frames < PAST_STEPS + 1 + FUTURE_STEPS:
            raise TritoolError(f"--frames must be >= {PAST_STEPS + 1 + FUTURE_STEPS} (1 s past + 5 s future at 10 Hz), "
                               f"got {self.frames}")
        if self.anchor_stride < 1:
            raise TritoolError(f"--anchor-stride must be >= 1, got {self.anchor_stride}")
        if self.render not in RENDER_MODES:
            raise TritoolError(f"--render must be one of {', '.join(RENDER_MODES)}, got {self.render!r}")
        if min(self.image_hw) < 8 or self.image_hw[0] * self.image_hw[1] > 4096 * 4096:
            raise TritoolError(f"image size {self.image_hw[0]}x{self.image_hw[1]} is out of range (8 .. 4096x4096)")
        try:
            rig_cameras(self.cameras)
        except KeyError as e:
            raise TritoolError(str(e.args[0])) from None


def _scene_job(job):
    seed, index, frames, image_hw, cameras, depth, quality, stride, render = job
    spec, info = make_planning_scene(seed, index, scenario_of(index), n_frames=frames)
    info["anchor_frames"] = info["anchor_frames"][::stride]
    info["rendered_frames"] = list(range(frames)) if render == "all" else list(info["anchor_frames"])
    info["group"] = maneuver_group(info)
    info.update(scene_record(spec, info, frames))
    extra = {"scenario": info["scenario"], "planning_seed": int(seed), "index": int(index)}
    fr = generate_scene(index, spec.name, frames, image_hw, cameras=cameras, jpeg_quality=quality,
                        with_depth=depth, spec=spec, extra=extra, frames=info["rendered_frames"])
    return info, fr


def scene_record(spec, info: dict, n_frames: int) -> dict:
    """{"frames": {"timestamp_ns", "T_world_ego"}, "objects": [...]} of a scene at every frame (module docstring)."""
    ts = [spec.frame_timestamp_ns(k) for k in range(n_frames)]
    poses = [spec.trajectory.T_world_ego_at_ns(t).reshape(-1).tolist() for t in ts]
    T_world_road = spec.trajectory.T_world_road
    yaw_road = float(np.arctan2(T_world_road[1, 0], T_world_road[0, 0]))
    objects = []
    for role, box_at in decisive_objects(spec):
        rows = []
        for t in ts:
            box = box_at(spec.time_s(t))
            p = T_world_road @ np.array([box.center[0], box.center[1], 0.0, 1.0])
            rows.append([float(p[0]), float(p[1]), float(np.angle(np.exp(1j * (box.yaw + yaw_road))))])
        objects.append({"role": role, "kind": box.kind, "size": [float(v) for v in box.size], "pose": rows})
    return {"frames": {"timestamp_ns": [int(t) for t in ts], "T_world_ego": poses}, "objects": objects}


def generate_planning_scenes(cfg: PlanningDataConfig, workers: int | None = 1,
                             progress: Callable[[int, int], None] | None = None) -> tuple[dict, list[dict]]:
    """({scene name: frames}, [scene info]) of the set; workers > 1 renders scenes in parallel processes
    (None: up to the CPU count); the output does not depend on it."""
    cfg.check()
    jobs = [(cfg.seed, i, cfg.frames, tuple(cfg.image_hw), tuple(cfg.cameras), cfg.depth, cfg.jpeg_quality,
             cfg.anchor_stride, cfg.render) for i in range(cfg.scenes)]
    workers = min(len(jobs), os.cpu_count() or 1) if workers is None else max(1, workers)
    results: dict[int, tuple] = {}
    if workers <= 1 or len(jobs) == 1:
        for j in jobs:
            results[j[1]] = _scene_job(j)
            if progress:
                progress(len(results), len(jobs))
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn")) as pool:
            futs = {pool.submit(_scene_job, j): j[1] for j in jobs}
            for f in as_completed(futs):
                results[futs[f]] = f.result()
                if progress:
                    progress(len(results), len(jobs))
    infos = [results[i][0] for i in range(len(jobs))]
    return {results[i][0]["name"]: results[i][1] for i in range(len(jobs))}, infos


def write_planning_data(out_dir: str | Path, cfg: PlanningDataConfig, workers: int | None = None,
                        progress: Callable[[int, int], None] | None = None) -> dict:
    """Render and write the set (see the module docstring). Returns a summary with the render rate."""
    from .nuscenes_writer import write_nuscenes

    cfg.check()
    out_dir = Path(out_dir)
    nus = out_dir / "nuscenes"
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    frames_by_scene, infos = generate_planning_scenes(cfg, workers, progress)
    render_s = time.perf_counter() - t0
    tmp = out_dir / f".nuscenes.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        write_nuscenes(frames_by_scene, tmp)
        (tmp / _MARKER).write_text(json.dumps({"generator_version": GENERATOR_VERSION, "planning": cfg.to_dict()},
                                              sort_keys=True) + "\n")
        (out_dir / SCENARIOS_JSON).unlink(missing_ok=True)  # the old set is unfinished from here on
        _clear_ours(nus)
        tmp.rename(nus)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    images = sum(len(i["rendered_frames"]) for i in infos) * len(cfg.cameras)
    doc = {"format": PLANNING_FORMAT, "config": cfg.to_dict(), "scenarios": list(PLANNING_SCENARIOS),
           "scenes": infos}
    write_json_atomic(out_dir / SCENARIOS_JSON, doc)
    counts = {s: sum(1 for i in infos if i["scenario"] == s) for s in PLANNING_SCENARIOS}
    return {"path": str(nus), "scenarios_json": str(out_dir / SCENARIOS_JSON), "scenes": cfg.scenes,
            "frames": cfg.scenes * cfg.frames, "rendered_frames": sum(len(i["rendered_frames"]) for i in infos),
            "images": images, "scenario_counts": counts,
            "render_s": render_s, "images_per_s": images / max(render_s, 1e-9),
            "bytes": sum(p.stat().st_size for p in nus.rglob("*") if p.is_file())}


def anchor_trajectory(scene: dict, frame: int, past_steps: int = PAST_STEPS,
                      future_steps: int = FUTURE_STEPS) -> dict:
    """The anchor's past + future of a scene entry of scenarios.json (tritool.tokens.trajectory.sample_trajectory
    of its per-frame ego poses) and its decisive objects in the ego frame at t0: {"xy" (S, 2), "yaw" (S,),
    "objects" (M, F + 1, 5), "objects_valid" (M,)}, objects at t0 and every future waypoint as
    (x, y, yaw, length, width)."""
    ts = np.asarray(scene["frames"]["timestamp_ns"], dtype=np.int64)
    poses = np.asarray(scene["frames"]["T_world_ego"], dtype=np.float64).reshape(-1, 4, 4)
    tr = sample_trajectory(ts, poses, int(ts[frame]), past_steps, future_steps)
    if not tr["valid"].all():
        raise TritoolError(f"scene {scene['name']} frame {frame}: trajectory not valid over {past_steps} past + "
                           f"{future_steps} future steps")
    T0 = poses[frame]
    yaw0 = float(np.arctan2(T0[1, 0], T0[0, 0]))
    objs = np.zeros((len(scene["objects"]), future_steps + 1, 5))
    for j, o in enumerate(scene["objects"]):
        pose = np.asarray(o["pose"], dtype=np.float64)[frame: frame + future_steps + 1]  # (F + 1, 3) world
        d = pose[:, :2] - T0[:2, 3]
        objs[j, :, :2] = d @ T0[:2, :2]  # R0^T d: world offsets into the ego frame at t0
        objs[j, :, 2] = np.angle(np.exp(1j * (pose[:, 2] - yaw0)))
        objs[j, :, 3], objs[j, :, 4] = o["size"][0], o["size"][1]
    return {"xy": tr["xy"], "yaw": tr["yaw"], "objects": objs, "objects_valid": np.ones(len(objs), bool)}


def read_scenarios(out_dir: str | Path) -> dict:
    """The scenarios.json of a finished set (one-line error naming the file when missing or malformed)."""
    p = Path(out_dir) / SCENARIOS_JSON
    if not p.is_file():
        raise TritoolError("no scenarios.json (not a planning set, or its generation did not finish)", p)
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise TritoolError(f"cannot read scenarios.json: {e}", p) from None
    if not isinstance(doc, dict) or doc.get("format") != PLANNING_FORMAT or not isinstance(doc.get("scenes"), list):
        raise TritoolError(f"not a {PLANNING_FORMAT} file", p)
    for s in doc["scenes"]:
        if not isinstance(s, dict) or not isinstance(s.get("name"), str) or s.get("scenario") not in PLANNING_SCENARIOS \
                or not isinstance(s.get("anchor_frames"), list):
            raise TritoolError(f"scene entry {str(s)[:80]!r} lacks name / a known scenario / anchor_frames", p)
        fr = s.get("frames")
        if not isinstance(fr, dict) or not isinstance(fr.get("timestamp_ns"), list) \
                or not isinstance(fr.get("T_world_ego"), list) or len(fr["T_world_ego"]) != len(fr["timestamp_ns"]) \
                or not all(isinstance(T, list) and len(T) == 16 for T in fr["T_world_ego"]) \
                or not isinstance(s.get("objects"), list):
            raise TritoolError(f"scene {s['name']}: no per-frame ego poses / objects (a set of planning version < 3?)", p)
        n = len(fr["timestamp_ns"])
        for o in s["objects"]:
            if not isinstance(o, dict) or len(o.get("size", [])) != 3 or len(o.get("pose", [])) != n:
                raise TritoolError(f"scene {s['name']}: object entry {str(o)[:60]!r} lacks size / a pose per frame", p)
    return doc
