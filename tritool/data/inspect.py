"""Summaries and full validation of a shards directory (the library side of `tritool inspect`)."""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from tritool.data.frame_shards import ShardSet
from tritool.data.validate import frame_problems
from tritool.geometry.camera import fov_deg


def summary(ds: ShardSet) -> dict:
    m = ds.manifest
    cams = []
    for c in m["rig"]:
        K = np.asarray(c["K"]).reshape(3, 3)
        T = np.asarray(c["T_ego_cam"]).reshape(4, 4)
        axis = T[:3, 2]
        hfov, vfov = fov_deg(K, c["width"], c["height"])
        cams.append({
            "name": c["name"], "width": c["width"], "height": c["height"],
            "hfov_deg": hfov, "vfov_deg": vfov, "position_m": T[:3, 3].tolist(),
            "yaw_deg": math.degrees(math.atan2(axis[1], axis[0])), "facing": c["facing"],
        })
    scenes = m["scenes"]
    return {
        "frames": m["totals"]["frames"],
        "shards": m["totals"]["shards"],
        "bytes": m["totals"]["bytes"],
        "scenes": scenes,
        "cameras": cams,
        "time_span_s": sum((s["t_end_ns"] - s["t_start_ns"]) / 1e9 for s in scenes),
        "source": m["source"],
        "skipped": len(m.get("skipped", [])),
    }


def validate(ds: ShardSet, on_row: Callable[[int, int], None] | None = None) -> list[dict]:
    """Full check of every row: shard hashes, decodable images, rigid poses, K, monotonic timestamps.

    Returns failures as {"row": "<shard file>#<row>", "scene", "frame_index", "problems": [...]}."""
    failures = []
    for i, s in enumerate(ds.manifest["shards"]):
        problem = ds.shard_problem(i)  # missing, outside the folder, other size or sha256 (hashed once)
        if problem is not None:
            failures.append({"row": s["file"], "problems": [problem]})
    if failures:
        return failures
    refs = ds.index()
    last: dict[str, int] = {}
    expected = ds.camera_names
    for n, ref in enumerate(refs):
        frame = ds.read_frame(ref)
        problems = frame_problems(frame, full_decode=True)
        if [c.name for c in frame.cameras] != expected:
            problems.append(f"cameras {[c.name for c in frame.cameras]} differ from manifest rig {expected}")
        if ref.scene in last and frame.timestamp_ns <= last[ref.scene]:
            problems.append(f"timestamp {frame.timestamp_ns} not after previous {last[ref.scene]}")
        last[ref.scene] = frame.timestamp_ns
        if problems:
            failures.append({
                "row": f"{ds.manifest['shards'][ref.shard]['file']}#{ref.batch}",
                "scene": ref.scene, "frame_index": ref.frame_index, "problems": problems,
            })
        if on_row:
            on_row(n + 1, len(refs))
    return failures
