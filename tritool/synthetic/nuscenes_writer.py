"""Write `Frame`s as a real nuScenes v1.0 layout (tables + files), deterministically.

    <out>/samples/<CHANNEL>/<logfile>__<CHANNEL>__<timestamp_us>.jpg     every image (all are key frames)
    <out>/depth/<CHANNEL>/<same stem>.png                               NON-STANDARD: ground-truth depth
    <out>/depth/depth_info.json                                         depth encoding (scale etc.)
    <out>/<version>/{scene,sample,sample_data,calibrated_sensor,sensor,ego_pose,log}.json
    <out>/<version>/{attribute,category,instance,sample_annotation,visibility,map}.json   empty lists
    <out>/README.md

nuScenes conventions: `calibrated_sensor` = ego <- sensor, rotation quaternion **w, x, y, z**,
`camera_intrinsic` 3x3 for the stored image size (OpenCV pixel centres); `ego_pose` = world <- ego,
w, x, y, z, one per sample_data timestamp, and its token equals the sample_data token (as in nuScenes);
timestamps in µs (= our ns / 1000, exact for our ns values); `prev`/`next` are "" at the ends.
One `log`, one `calibrated_sensor` per camera and one `sample` per frame per scene; `sensor` is shared.
Tokens are md5 hex digests of readable names, tables are sorted and written with sorted keys, so the
output is byte-identical for identical frames.
Depth PNGs are uint16, metres = value * depth_scale (see depth_info.json), 0 = no surface (sky).
"""

from __future__ import annotations

import hashlib
import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from tritool.atomic import write_bytes_atomic
from tritool.data.frame import Frame
from tritool.errors import TritoolError
from tritool.geometry.se3 import R_to_quat_wxyz

EMPTY_TABLES = ("attribute", "category", "instance", "sample_annotation", "visibility", "map")


def token(*parts) -> str:
    """Deterministic 32-hex nuScenes-style token from readable parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _us(ts_ns: int, where: str) -> int:
    if int(ts_ns) % 1000:
        raise TritoolError(f"timestamp {ts_ns} ns is not a whole number of µs; nuScenes stores µs", where)
    return int(ts_ns) // 1000


def _pose_record(T: np.ndarray) -> tuple[list[float], list[float]]:
    T = np.asarray(T, dtype=np.float64)
    return [float(v) for v in T[:3, 3]], [float(v) for v in R_to_quat_wxyz(T[:3, :3])]


def _dump(obj) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()


def _safe(name: str, where: str) -> str:
    if not name or any(c in name for c in "/\\ \t\n") or name.startswith("."):
        raise TritoolError(f"name {name!r} cannot be used in a file path", where)
    return name


README = """# Synthetic sample rig, nuScenes v1.0 layout

Written by `tritool sample-data` (tritool.synthetic): procedural street scenes ray-cast into a
7-camera rig (4 front-facing, 3 rear-facing), exact calibrations, ground-truth depth.

- `{version}/*.json`: real nuScenes v1.0 table schema. `calibrated_sensor` is ego<-camera with rotation
  quaternion w, x, y, z and `camera_intrinsic` (3x3, pixel centres at integers, no distortion);
  `ego_pose` is world<-ego (w, x, y, z) at every image's own timestamp (token = sample_data token);
  timestamps are microseconds. Every image is a key frame (10 Hz), so everything is under `samples/`.
  Camera channels are the rig's own names (CAM_FRONT_WIDE, CAM_FRONT_TELE, ...), not the six nuScenes ones.
  Annotation tables (attribute, category, instance, sample_annotation, visibility, map) are empty lists.
- `samples/<CHANNEL>/<stem>.jpg`: images.
- `depth/<CHANNEL>/<stem>.png` (not part of nuScenes): 16-bit PNG, camera-frame z of the first surface
  hit, metres = value * {depth_scale}; 0 = no surface (sky). Same stem as the image. See depth/depth_info.json.

Conventions: ego frame x forward, y left, z up, origin on the ground under the rear axle; cameras OpenCV
(x right, y down, z forward).
"""


def write_nuscenes(frames_by_scene: dict[str, list[Frame]], out_dir: str | Path,
                   version: str = "v1.0-synthetic") -> dict:
    """Write frames as nuScenes tables + images (+ depth). Returns {"images": n, "samples": n, "scenes": n}."""
    out = Path(out_dir)
    _safe(version, str(out))
    tables = {k: [] for k in ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "log")}
    sensors: dict[str, str] = {}
    depth_scales = set()
    n_images = 0
    files: dict[str, bytes] = {}

    for scene_name in sorted(frames_by_scene):
        frames = sorted(frames_by_scene[scene_name], key=lambda f: f.timestamp_ns)
        where = f"scene {scene_name}"
        _safe(scene_name, where)
        if not frames:
            raise TritoolError("scene has no frames", where)
        logfile = f"synthetic-{scene_name}"
        log_tok = token("log", scene_name)
        scene_tok = token("scene", scene_name)
        date = datetime.fromtimestamp(frames[0].timestamp_ns // 1_000_000_000, tz=timezone.utc).strftime("%Y-%m-%d")
        tables["log"].append({"token": log_tok, "logfile": logfile, "vehicle": "synthetic-ego",
                              "date_captured": date, "location": "synthetic-town"})
        sample_toks = [token("sample", scene_name, f.frame_index, f.timestamp_ns) for f in frames]
        desc = ""
        try:
            extra = json.loads(frames[0].cameras[0].extra_json or "{}").get("synthetic", {})
            if "seed" in extra:
                desc = f"synthetic street scene (tritool.synthetic), seed {extra['seed']}"
            if "scenario" in extra:
                desc += f", planning scenario {extra['scenario']}"
        except (ValueError, IndexError, AttributeError):
            desc = ""
        tables["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": len(frames),
                                "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                                "name": scene_name, "description": desc or "synthetic street scene"})
        calib: dict[str, str] = {}
        chains: dict[str, list[dict]] = {}
        for i, f in enumerate(frames):
            tables["sample"].append({"token": sample_toks[i], "timestamp": _us(f.timestamp_ns, where),
                                     "scene_token": scene_tok,
                                     "prev": sample_toks[i - 1] if i > 0 else "",
                                     "next": sample_toks[i + 1] if i + 1 < len(frames) else ""})
            for cam in f.cameras:
                cwhere = f"{where} frame {f.frame_index} camera {cam.name}"
                ch = _safe(cam.name, cwhere)
                if cam.T_world_ego is None:
                    raise TritoolError("camera image has no T_world_ego; nuScenes needs an ego_pose per image", cwhere)
                if cam.image_format != "jpeg":
                    raise TritoolError(f"nuScenes images are JPEG, got {cam.image_format}", cwhere)
                if ch not in sensors:
                    sensors[ch] = token("sensor", ch)
                    tables["sensor"].append({"token": sensors[ch], "channel": ch, "modality": "camera"})
                if ch not in calib:
                    calib[ch] = token("calibrated_sensor", scene_name, ch)
                    tr, rot = _pose_record(cam.T_ego_cam)
                    tables["calibrated_sensor"].append({
                        "token": calib[ch], "sensor_token": sensors[ch], "translation": tr, "rotation": rot,
                        "camera_intrinsic": [[float(v) for v in row] for row in np.asarray(cam.K, dtype=np.float64)],
                    })
                ts_us = _us(cam.timestamp_ns, cwhere)
                stem = f"{logfile}__{ch}__{ts_us}"
                sd_tok = token("sample_data", scene_name, ch, ts_us)
                rec = {"token": sd_tok, "sample_token": sample_toks[i], "ego_pose_token": sd_tok,
                       "calibrated_sensor_token": calib[ch], "timestamp": ts_us, "fileformat": "jpg",
                       "is_key_frame": True, "height": int(cam.height), "width": int(cam.width),
                       "filename": f"samples/{ch}/{stem}.jpg", "prev": "", "next": ""}
                chains.setdefault(ch, []).append(rec)
                tr, rot = _pose_record(cam.T_world_ego)
                tables["ego_pose"].append({"token": sd_tok, "timestamp": ts_us, "translation": tr, "rotation": rot})
                if rec["filename"] in files:
                    raise TritoolError(f"two images map to {rec['filename']}", cwhere)
                files[rec["filename"]] = cam.image_bytes
                if cam.depth_bytes is not None:
                    files[f"depth/{ch}/{stem}.png"] = cam.depth_bytes
                    depth_scales.add(float(cam.depth_scale))
                n_images += 1
        for ch in sorted(chains):
            recs = sorted(chains[ch], key=lambda r: r["timestamp"])
            for j, r in enumerate(recs):
                r["prev"] = recs[j - 1]["token"] if j > 0 else ""
                r["next"] = recs[j + 1]["token"] if j + 1 < len(recs) else ""
            tables["sample_data"].extend(recs)

    if len(depth_scales) > 1:
        raise TritoolError(f"mixed depth scales {sorted(depth_scales)}; one per dataset", str(out))
    for rel, data in sorted(files.items()):
        write_bytes_atomic(out / rel, data)
    vdir = out / version
    tables["sensor"].sort(key=lambda r: r["channel"])
    for name, rows in sorted(tables.items()):
        write_bytes_atomic(vdir / f"{name}.json", _dump(rows))
    for name in EMPTY_TABLES:
        write_bytes_atomic(vdir / f"{name}.json", _dump([]))
    depth_scale = depth_scales.pop() if depth_scales else None
    if depth_scale is not None:
        write_bytes_atomic(out / "depth" / "depth_info.json", _dump({
            "encoding": "png uint16",
            "depth_scale_m_per_unit": depth_scale,
            "value": "camera-frame z (OpenCV, metres = value * depth_scale_m_per_unit) of the first surface hit",
            "no_depth_value": 0,
            "path": "depth/<CHANNEL>/<stem>.png for samples/<CHANNEL>/<stem>.jpg",
        }))
    write_bytes_atomic(out / "README.md", README.format(version=version, depth_scale=depth_scale).encode())
    return {"images": n_images, "samples": len(tables["sample"]), "scenes": len(tables["scene"]), "version": version}
