"""Synthetic scenes -> a DGP SceneDataset (the layout `data/sources/dgp` reads), with a ray-cast LiDAR.

    <out>/scene_dataset_v1.0.json              scene_splits: "0" (train) all scenes but the last, "1" (val) the last
    <out>/<scene>/scene_<sha1>.json            samples (LIDAR + cameras per frame) and their datums
    <out>/<scene>/calibration/<sha1>.json      names, intrinsics (fx, fy, cx, cy, skew), extrinsics vehicle <- sensor
    <out>/<scene>/rgb/<CAMERA>/<ticks>.jpg     the rendered JPEGs, bytes as generate_scene made them
    <out>/<scene>/point_cloud/LIDAR/<ticks>.npz   `data` (N, 4) float64: X, Y, Z (LiDAR frame), INTENSITY

As DDAD writes it: timestamps are 100 ns ticks written into the microsecond Timestamp field (so the
reader's "auto" rule has to recognise them), datum poses are world <- sensor at each datum's own time,
rotations w-first by name. The LiDAR sits at T_VEHICLE_LIDAR (yawed, unlike the shared sample's identity),
fires at the frame time (the cameras up to 30 ms later, the ego moving) and sees the scene through six
virtual pinhole views around its z axis (LIDAR_ROWS x LIDAR_COLS rays each, +-LIDAR_HALF_ELEVATION_DEG):
its points lie exactly on the rendered surfaces, so the depth the reader makes from them can be checked
against the cameras' ground-truth depth. Keys are sha1 digests of readable names; JSON is written with
sorted keys: the same frames give the same bytes.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from tritool.atomic import write_bytes_atomic
from tritool.data.frame import Frame
from tritool.geometry.camera import make_K, pixel_grid, unproject
from tritool.geometry.se3 import R_to_quat_wxyz, make_T, transform_points

from .raycast import render_view
from .scene import SceneSpec

LIDAR = "LIDAR"
T_VEHICLE_LIDAR = make_T([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], [0.6, 0.0, 1.9])  # yaw +90 deg
LIDAR_ROWS, LIDAR_COLS, LIDAR_HALF_ELEVATION_DEG = 32, 192, 20.0


def _key(*parts) -> str:
    return hashlib.sha1("/".join(str(p) for p in parts).encode()).hexdigest()


def _ticks(ts_ns: int) -> int:
    if int(ts_ns) % 100:
        raise ValueError(f"timestamp {ts_ns} ns is not a whole number of 100 ns ticks")
    return int(ts_ns) // 100


def _timestamp_text(ticks: int) -> str:
    """The Timestamp text DDAD writes for `ticks` (100 ns units, read by DGP as microseconds)."""
    seconds, micros = divmod(int(ticks), 1_000_000)
    return datetime.fromtimestamp(seconds, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%S") + f".{micros:06d}Z"


def _pose(T: np.ndarray) -> dict:
    T = np.asarray(T, dtype=np.float64)
    w, x, y, z = (float(v) for v in R_to_quat_wxyz(T[:3, :3]))
    return {"rotation": {"qw": w, "qx": x, "qy": y, "qz": z},
            "translation": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])}}


def _dump(obj) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()


def lidar_sweep(scene: SceneSpec, timestamp_ns: int) -> np.ndarray:
    """Ray-cast LiDAR points (N, 4) float64 (X, Y, Z in the LiDAR frame, INTENSITY in [0, 1]) of `scene` at
    `timestamp_ns`, from the ego pose at that time (module docstring)."""
    t = scene.time_s(timestamp_ns)
    T_road_lidar = scene.trajectory.T_road_ego(t) @ T_VEHICLE_LIDAR
    fx = (LIDAR_COLS / 2) / math.tan(math.radians(30.0))  # six 60-degree views
    fy = (LIDAR_ROWS / 2) / math.tan(math.radians(LIDAR_HALF_ELEVATION_DEG))
    K = make_K(fx, fy, (LIDAR_COLS - 1) / 2, (LIDAR_ROWS - 1) / 2)
    uv = pixel_grid(LIDAR_ROWS, LIDAR_COLS)
    out = []
    for k in range(6):
        a = math.radians(60.0 * k)
        # OpenCV view looking along (cos a, sin a, 0) of the LiDAR frame: x right, y down
        R = np.array([[math.sin(a), 0.0, math.cos(a)], [-math.cos(a), 0.0, math.sin(a)], [0.0, -1.0, 0.0]])
        T_lidar_view = make_T(R, [0.0, 0.0, 0.0])
        rgb, depth = render_view(scene, K, T_road_lidar @ T_lidar_view, (LIDAR_ROWS, LIDAR_COLS), t)
        hit = depth > 0
        p = transform_points(T_lidar_view, unproject(K, np.eye(4), uv[hit], depth[hit].astype(np.float64)))
        out.append(np.concatenate([p, rgb[hit].mean(axis=1, keepdims=True) / 255.0], axis=1))
    return np.concatenate(out).astype(np.float64)


def write_dgp(frames_by_scene: dict[str, list[Frame]], sweeps_by_scene: dict[str, list[np.ndarray]],
              out_dir: str | Path) -> dict:
    """Write the scenes (frames from generate_scene; one LiDAR sweep (N, 4) per frame, at the frame's
    timestamp) as a DGP SceneDataset under `out_dir`. Returns {path, scenes, samples, images, files}."""
    out_dir = Path(out_dir)
    names = sorted(frames_by_scene)
    n_images = n_samples = 0
    for name in names:
        frames, sweeps = frames_by_scene[name], sweeps_by_scene[name]
        folder = out_dir / name
        cams = [c.name for c in frames[0].cameras]
        calib = {"names": [LIDAR, *cams],
                 "intrinsics": [{"cx": 0.0, "cy": 0.0, "fx": 0.0, "fy": 0.0, "skew": 0.0}],
                 "extrinsics": [_pose(T_VEHICLE_LIDAR)]}
        for c in frames[0].cameras:
            K = np.asarray(c.K, dtype=np.float64)
            calib["intrinsics"].append({"cx": float(K[0, 2]), "cy": float(K[1, 2]), "fx": float(K[0, 0]),
                                        "fy": float(K[1, 1]), "skew": float(K[0, 1])})
            calib["extrinsics"].append(_pose(c.T_ego_cam))
        calib_bytes = _dump(calib)
        calib_key = hashlib.sha1(calib_bytes).hexdigest()
        write_bytes_atomic(folder / "calibration" / f"{calib_key}.json", calib_bytes)
        samples, data = [], []
        for k, (frame, sweep) in enumerate(zip(frames, sweeps)):
            ticks = _ticks(frame.timestamp_ns)
            buf = io.BytesIO()
            np.savez_compressed(buf, data=np.asarray(sweep, dtype=np.float64))
            lidar_file = f"point_cloud/{LIDAR}/{ticks}.npz"
            write_bytes_atomic(folder / lidar_file, buf.getvalue())
            keys = [_key(name, LIDAR, ticks)]
            data.append({"key": keys[0], "id": {"index": "0", "log": name, "name": LIDAR,
                                                "timestamp": _timestamp_text(ticks)},
                         "datum": {"point_cloud": {"annotations": {}, "filename": lidar_file, "metadata": {},
                                                   "point_fields": [], "point_format": ["X", "Y", "Z", "INTENSITY"],
                                                   "pose": _pose(frame.T_world_ego @ T_VEHICLE_LIDAR)}},
                         "next_key": "", "prev_key": ""})
            for c in frame.cameras:
                cticks = _ticks(c.timestamp_ns)
                image_file = f"rgb/{c.name}/{cticks}.jpg"
                write_bytes_atomic(folder / image_file, c.image_bytes)
                keys.append(_key(name, c.name, cticks))
                data.append({"key": keys[-1], "id": {"index": "0", "log": name, "name": c.name,
                                                     "timestamp": _timestamp_text(cticks)},
                             "datum": {"image": {"annotations": {}, "channels": 3, "filename": image_file,
                                                 "height": int(c.height), "metadata": {},
                                                 "pose": _pose(c.T_world_ego @ c.T_ego_cam), "width": int(c.width)}},
                             "next_key": "", "prev_key": ""})
                n_images += 1
            samples.append({"calibration_key": calib_key, "datum_keys": keys, "metadata": {},
                            "id": {"index": str(k), "log": name, "name": "", "timestamp": _timestamp_text(ticks)}})
            n_samples += 1
        scene = {"name": name, "description": f"synthetic street scene (tritool.synthetic), {name}",
                 "log": name, "metadata": {}, "ontologies": {}, "samples": samples, "data": data}
        scene_bytes = _dump(scene)
        write_bytes_atomic(folder / f"scene_{hashlib.sha1(scene_bytes).hexdigest()}.json", scene_bytes)
    scene_files = {n: next(str(p.relative_to(out_dir)) for p in (out_dir / n).glob("scene_*.json")) for n in names}
    splits = {"0": {"filenames": [scene_files[n] for n in names[:-1]] or [scene_files[names[-1]]]},
              "1": {"filenames": [scene_files[names[-1]]]}}
    write_bytes_atomic(out_dir / "scene_dataset_v1.0.json", _dump({
        "metadata": {"name": "tritool synthetic DGP", "version": "1", "origin": "PUBLIC",
                     "description": "tritool sample-data --scenario dgp", "available_annotation_types": []},
        "scene_splits": splits}))
    files = [p for p in out_dir.rglob("*") if p.is_file()]
    return {"path": str(out_dir), "scenes": names, "samples": n_samples, "images": n_images, "files": len(files)}


def write_dgp_sample(out_dir: str | Path, scenes: int = 2, frames: int = 3, image_hw=None,
                     cameras=None, seed: int = 0) -> dict:
    """`tritool sample-data --scenario dgp`: `scenes` synthetic scenes (seeds seed, seed+1, ...) of `frames`
    frames in the rig (or `cameras`) with their LiDAR, as a DGP SceneDataset in `out_dir` (a folder this
    command wrote, or new/empty). Returns write_dgp's summary plus `frames_by_scene` (the rendered frames,
    with ground-truth depth) and `sweeps_by_scene` (the LiDAR points written), for tests."""
    from .generate import _MARKER, GENERATOR_VERSION, _clear_ours, generate_scene
    from .rig import DEFAULT_IMAGE_HW
    from .scene import make_scene

    out_dir = Path(out_dir)
    _clear_ours(out_dir)
    frames_by_scene, sweeps_by_scene = {}, {}
    for i in range(scenes):
        name = f"dgp-{i:04d}"
        spec = make_scene(seed + i, name)
        frames_by_scene[name] = generate_scene(seed + i, name, frames, image_hw or DEFAULT_IMAGE_HW,
                                               cameras=cameras, spec=spec)
        sweeps_by_scene[name] = [lidar_sweep(spec, f.timestamp_ns) for f in frames_by_scene[name]]
    summary = write_dgp(frames_by_scene, sweeps_by_scene, out_dir)
    (out_dir / _MARKER).write_text(json.dumps({"generator_version": GENERATOR_VERSION, "scenario": "dgp",
                                               "scenes": scenes, "seed": seed}, sort_keys=True) + "\n")
    return {**summary, "frames_by_scene": frames_by_scene, "sweeps_by_scene": sweeps_by_scene}
