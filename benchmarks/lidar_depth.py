"""LiDAR depth at real size (issue 24 item 1): one sweep projected into one camera, per camera, against
decoding that camera's JPEG once at full size (what any reader of the image pays), both in this process.

    python benchmarks/lidar_depth.py [--repeats 20] [--out r.json]

Uses the real samples in ../shared/data (skipped where absent): DGP dgp-scene-3cam (1936x1216, a 40,733-point
sweep, three cameras) and nuScenes nuscenes-one-sample (1600x900, a 34,688-point LIDAR_TOP sweep, six cameras).
Times, median over --repeats, per camera:
  project_ms   geometry.depth.points_depth_image: transform, project, nearest point per pixel
  png_ms       the whole label as ingest makes it (sources.lidar.lidar_depth_png: + counts + 16-bit PNG)
  decode_ms    data/images.decode_rgb of the camera's JPEG at full size (the baseline)
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "data"


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def _cases():
    """(dataset, camera, points (N, 3) in the LiDAR frame, T_lidar_cam, K, W, H, JPEG bytes) per camera."""
    from tritool.data.sources import open_source
    from tritool.data.sources.dgp.records import read_points
    from tritool.geometry.se3 import invert_T

    root = SHARED / "dgp-scene-3cam"
    if root.is_dir():
        src = open_source(root, "dgp", {"lidar_depth": False})
        unit = src.units()[0]
        frame = next(iter(src.frames(unit)))
        scene = json.loads(Path(unit.files[0]).read_text())
        data = {d["key"]: d for d in scene["data"]}
        sample = min(scene["samples"], key=lambda s: s["id"]["timestamp"])
        lidar = next(data[k] for k in sample["datum_keys"] if data[k]["id"]["name"] == "LIDAR")
        pc = lidar["datum"]["point_cloud"]
        pts = read_points((root / "scene_01" / pc["filename"]).read_bytes(), pc["point_format"], "bench")
        # the LIDAR's extrinsic is the identity here: T_world_lidar = the frame's vehicle pose
        for c in frame.cameras:
            T_lidar_cam = invert_T(frame.T_world_ego) @ c.T_world_ego @ c.T_ego_cam
            yield "dgp", c.name, pts, T_lidar_cam, c.K, c.width, c.height, c.image_bytes
    root = SHARED / "nuscenes-one-sample"
    if root.is_dir():
        src = open_source(root, "nuscenes", {"lidar_depth": True})
        unit = src.units()[0]
        frame = next(iter(src.frames(unit)))
        rec = src._lidar_sample_data()[unit.id][0]  # the sample's one LIDAR_TOP sweep, as ingest reads it
        pts, T_world_lidar, _ = src._lidar_sweep(unit.id, rec["timestamp"], rec["sample_token"])
        for c in frame.cameras:
            yield "nuscenes", c.name, pts, invert_T(T_world_lidar) @ c.T_world_ego @ c.T_ego_cam, c.K, c.width, \
                c.height, c.image_bytes


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    import cv2

    from tritool.data.images import decode_rgb
    from tritool.data.sources.lidar import lidar_depth_png
    from tritool.geometry.depth import points_depth_image

    cv2.setNumThreads(1)
    rows = []
    for ds, cam, pts, T, K, W, H, jpeg in _cases():
        project = _median_ms(lambda: points_depth_image(pts, T, K, W, H), args.repeats)
        png = _median_ms(lambda: lidar_depth_png(pts, T, K, W, H, "bench"), args.repeats)
        decode = _median_ms(lambda: decode_rgb(jpeg, "jpeg", "bench", W, H), args.repeats)
        rows.append({"dataset": ds, "camera": cam, "size": f"{W}x{H}", "points": int(len(pts)),
                     "project_ms": round(project, 2), "png_ms": round(png, 2), "decode_ms": round(decode, 2),
                     "png_over_decode": round(png / decode, 3)})
        print(json.dumps(rows[-1]))
    by = {}
    for r in rows:
        by.setdefault(r["dataset"], []).append(r)
    summary = {ds: {k: round(statistics.median(r[k] for r in rs), 3)
                    for k in ("project_ms", "png_ms", "decode_ms", "png_over_decode")} for ds, rs in by.items()}
    result = {"per_camera": rows, "median_per_dataset": summary}
    print(json.dumps(summary))
    if args.out:
        from tritool.atomic import write_json_atomic

        write_json_atomic(args.out, result)
    return result


if __name__ == "__main__":
    main()
