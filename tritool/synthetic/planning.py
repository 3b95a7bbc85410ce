"""The planning set on demand: `tritool sample-data --scenario planning --out DIR` (never committed).

    DIR/nuscenes/        the scenes in the nuScenes v1.0 layout (`tritool ingest DIR/nuscenes --out SHARDS`);
                         each scene's description names its scenario
    DIR/scenarios.json   {"config": the options, "scenes": [{name, scenario, seed, anchor_frames, params, ...}]}

Scene i of a set is `make_planning_scene(seed, i, scenario_of(i))` (the five scenarios in turn), so the set is
a pure function of its config; scenarios.json is written last, so a set without it is unfinished.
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

from tritool.atomic import write_json_atomic
from tritool.errors import TritoolError

from .generate import _MARKER, GENERATOR_VERSION, SAMPLE_JPEG_QUALITY, _clear_ours, generate_scene
from .rig import FRONT_CAMERAS, rig_cameras
from .scenarios import FUTURE_STEPS, PAST_STEPS, PLANNING_FRAMES, PLANNING_SCENARIOS, make_planning_scene, scenario_of

SCENARIOS_JSON = "scenarios.json"
PLANNING_FORMAT = "tritool-planning-scenes"
PLANNING_VERSION = 2  # 2: no traffic in the other lanes


@dataclass
class PlanningDataConfig:
    scenes: int = 120
    seed: int = 0
    frames: int = PLANNING_FRAMES
    image_hw: tuple[int, int] = (48, 72)  # small: rendering is most of the set's cost (~15 ms a 48x72 image)
    cameras: tuple[str, ...] = FRONT_CAMERAS  # the paper's driving setup: the 4 front-facing cameras
    depth: bool = False
    jpeg_quality: int = SAMPLE_JPEG_QUALITY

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
        if min(self.image_hw) < 8 or self.image_hw[0] * self.image_hw[1] > 4096 * 4096:
            raise TritoolError(f"image size {self.image_hw[0]}x{self.image_hw[1]} is out of range (8 .. 4096x4096)")
        try:
            rig_cameras(self.cameras)
        except KeyError as e:
            raise TritoolError(str(e.args[0])) from None


def _scene_job(job):
    seed, index, frames, image_hw, cameras, depth, quality = job
    spec, info = make_planning_scene(seed, index, scenario_of(index), n_frames=frames)
    extra = {"scenario": info["scenario"], "planning_seed": int(seed), "index": int(index)}
    fr = generate_scene(index, spec.name, frames, image_hw, cameras=cameras, jpeg_quality=quality,
                        with_depth=depth, spec=spec, extra=extra)
    return info, fr


def generate_planning_scenes(cfg: PlanningDataConfig, workers: int | None = 1,
                             progress: Callable[[int, int], None] | None = None) -> tuple[dict, list[dict]]:
    """({scene name: frames}, [scene info]) of the set; workers > 1 renders scenes in parallel processes
    (None: up to the CPU count); the output does not depend on it."""
    cfg.check()
    jobs = [(cfg.seed, i, cfg.frames, tuple(cfg.image_hw), tuple(cfg.cameras), cfg.depth, cfg.jpeg_quality)
            for i in range(cfg.scenes)]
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
    images = cfg.scenes * cfg.frames * len(cfg.cameras)
    doc = {"format": PLANNING_FORMAT, "config": cfg.to_dict(), "scenarios": list(PLANNING_SCENARIOS),
           "scenes": infos}
    write_json_atomic(out_dir / SCENARIOS_JSON, doc)
    counts = {s: sum(1 for i in infos if i["scenario"] == s) for s in PLANNING_SCENARIOS}
    return {"path": str(nus), "scenarios_json": str(out_dir / SCENARIOS_JSON), "scenes": cfg.scenes,
            "frames": cfg.scenes * cfg.frames, "images": images, "scenario_counts": counts,
            "render_s": render_s, "images_per_s": images / max(render_s, 1e-9),
            "bytes": sum(p.stat().st_size for p in nus.rglob("*") if p.is_file())}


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
    return doc
