"""A synthetic clip in NVIDIA PhysicalAI-Autonomous-Vehicles' layout: the procedural street scene through 7
f-theta cameras named as the dataset's Hyperion 8 rig, as H.264 MP4 (PyAV) with per-frame timestamps, f-theta
intrinsics, rig extrinsics and 100 Hz egomotion, packed in chunk zips as the dataset is.

The layout written (the reader, tritool/data/sources/physical_ai_av/, documents where each fact comes from):

    features.csv                       feature, directory, chunk_path, clip_files_in_zip (JSON) - the devkit's
    clip_index.parquet                 clip_id (pandas index), chunk, split, clip_is_valid
    metadata/feature_presence.parquet  clip_id (index), one bool column per feature
    camera/<cam>/<cam>.chunk_0000.zip  {clip_id}.<cam>.mp4, {clip_id}.<cam>.timestamps.parquet (timestamp, us)
    labels/egomotion/egomotion.chunk_0000.zip      {clip_id}.egomotion.parquet
    calibration/camera_intrinsics/camera_intrinsics.chunk_0000.parquet   (clip_id, camera_name) index
    calibration/sensor_extrinsics/sensor_extrinsics.chunk_0000.parquet   (clip_id, sensor_name) index

What is synthetic, chosen here (not the dataset's numbers): the mounts (rig.CameraSpec-style positions and
angles for the dataset's seven camera names and fields of view), the lens polynomial's shape
(`FW_SHAPE`, scaled per camera so the image's horizontal edge is at half the camera's field of view;
the backward polynomial a least-squares fit of its inverse, as the dataset ships two independent fits),
each camera's time offset (asynchronous cameras, as the dataset's wiki says they are), the principal point
offsets. Timestamps are clip-relative microseconds (the wiki: "0 to 20,000,000"); images are rendered from
the ego pose at their own timestamp; egomotion is anchor <- rig with the anchor at the rig's pose at the
clip's first egomotion sample. Parquet files carry pandas' index metadata, written here without pandas, so
the devkit's `pd.read_parquet(f).loc[clip_id]` works on them (tests/data/test_physical_ai_av.py reads
them with the devkit). Deterministic: the same arguments give the same bytes.
"""

from __future__ import annotations

import fractions
import io
import json
import math
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tritool.data.video import write_mp4
from tritool.geometry.camera import ftheta_angle_at_radius, ftheta_fit_backward, pixel_grid
from tritool.geometry.se3 import R_to_quat_xyzw, invert_T

from .raycast import render_view
from .rig import CameraSpec
from .scene import SceneSpec, make_scene

# The seven cameras of PhysicalAI-AV's Hyperion 8 rig, by the dataset's names, with synthetic mounts:
# (name, horizontal field of view, position in the rig frame, yaw, pitch, roll, principal point offset,
# time offset after the clip's frame clock, in ns as CameraSpec keeps it, multiples of 1000).
PAI_RIG: tuple[CameraSpec, ...] = (
    CameraSpec("camera_front_wide_120fov", 120.0, (1.90, 0.00, 1.55), 0.0, 4.0, 0.0, (0.004, -0.006), 0, "front"),
    CameraSpec("camera_front_tele_30fov", 30.0, (1.95, 0.12, 1.50), 0.0, 1.0, 0.3, (0.006, 0.004), 4_000_000,
               "front"),
    CameraSpec("camera_cross_left_120fov", 120.0, (2.10, 0.85, 1.10), 70.0, 8.0, -0.5, (-0.004, 0.006), 8_000_000,
               "front"),
    CameraSpec("camera_cross_right_120fov", 120.0, (2.10, -0.85, 1.10), -70.0, 8.0, 0.5, (0.006, 0.002), 12_000_000,
               "front"),
    CameraSpec("camera_rear_left_70fov", 70.0, (1.05, 0.98, 1.20), 135.0, 3.0, 0.4, (0.0, 0.004), 16_000_000, "rear"),
    CameraSpec("camera_rear_right_70fov", 70.0, (1.05, -0.98, 1.20), -135.0, 3.0, -0.4, (0.002, 0.0), 20_000_000,
               "rear"),
    CameraSpec("camera_rear_tele_30fov", 30.0, (-1.00, 0.00, 1.45), 180.0, 2.0, 0.0, (0.0, 0.006), 24_000_000, "rear"),
)
PAI_CAMERA_NAMES: tuple[str, ...] = tuple(c.name for c in PAI_RIG)
# r(theta) / scale: the research notes' 1920-px lens [0, 1000, -15, -45, 4] / 1000 (barrel, rises to pi)
FW_SHAPE = (0.0, 1.0, -0.015, -0.045, 0.004)
VIDEO_FPS = 30.0
MP4_TIME_BASE = fractions.Fraction(1, 15360)
MP4_TICKS_PER_FRAME = 512
EGOMOTION_HZ = 100.0
CHUNK = 0
CAMERA_CLOCK_START_US = 20_000  # the cameras' frame clock starts 20 ms into the clip; egomotion at 0
FEATURE_CSV_HEADER = "feature,directory,chunk_path,clip_files_in_zip"
# Zip members carry this date (zip stores local time without a zone): the same bytes on every run.
ZIP_DATE = (2025, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class Lens:
    """One camera's f-theta intrinsics as the dataset stores them: cx, cy in NVIDIA's pixel frame (pixel i
    covers [i, i + 1), centre at i + 0.5), fw_poly / bw_poly (5 coefficients each), width, height."""

    width: int
    height: int
    cx: float
    cy: float
    fw_poly: tuple[float, ...]
    bw_poly: tuple[float, ...]


def lens_for(cam: CameraSpec, image_hw: tuple[int, int]) -> Lens:
    H, W = int(image_hw[0]), int(image_hw[1])
    cx = W / 2.0 + cam.principal_offset[0] * W
    cy = H / 2.0 + cam.principal_offset[1] * H
    shape = np.polynomial.Polynomial(FW_SHAPE)
    scale = (W / 2.0) / shape(math.radians(cam.hfov_deg) / 2.0)
    fw = tuple(float(c * scale) for c in FW_SHAPE)
    corner = math.hypot(max(cx, W - cx), max(cy, H - cy))
    fit_to = float(ftheta_angle_at_radius(fw, corner)) + math.radians(5.0)  # past the corners, as a real fit
    bw = tuple(float(c) for c in ftheta_fit_backward(fw, fit_to))
    return Lens(W, H, cx, cy, fw, bw)


def ftheta_rays(lens: Lens) -> np.ndarray:
    """(H, W, 3) camera-frame rays with unit z of every pixel centre, through the exact inverse of the forward
    polynomial (so the image follows fw_poly exactly; bw_poly is only a fit of it). Pixel centres at
    integers + 0.5 in the lens's (NVIDIA) frame."""
    uv = pixel_grid(lens.height, lens.width) + 0.5
    du, dv = uv[..., 0] - lens.cx, uv[..., 1] - lens.cy
    r = np.hypot(du, dv)
    theta = ftheta_angle_at_radius(lens.fw_poly, r)
    if theta.max() >= math.radians(89.0):
        raise ValueError("synthetic f-theta lens sees 89 degrees or more off-axis; a unit-z ray cannot hold it")
    t = np.where(r > 0, np.tan(theta) / np.where(r > 0, r, 1.0), 0.0)
    return np.stack([du * t, dv * t, np.ones_like(r)], -1)


def render_ftheta(scene: SceneSpec, cam: CameraSpec, lens: Lens, clip_us: int, clip_start_ns: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB of `cam` through `lens` at clip time `clip_us`, rendered from the ego pose then."""
    t = scene.time_s(clip_start_ns + int(clip_us) * 1000)
    T_road_cam = scene.trajectory.T_road_ego(t) @ cam.T_ego_cam
    rgb, _ = render_view(scene, None, T_road_cam, (lens.height, lens.width), t, rays_cam=ftheta_rays(lens))
    return rgb


# ------------------------------------------------------------------------------------------ parquet


def _pandas_metadata(table: pa.Table, index: Sequence[str]) -> bytes:
    """pandas' schema metadata (the `pandas` key pyarrow writes from a DataFrame), so pd.read_parquet makes
    `index` the (multi-)index; pyarrow alone reads plain columns."""
    def kind(t: pa.DataType) -> tuple[str, str]:
        if pa.types.is_integer(t):
            return "int64", "int64"
        if pa.types.is_floating(t):
            return "float64", "float64"
        if pa.types.is_boolean(t):
            return "bool", "bool"
        return "unicode", "object"

    columns = []
    for f in table.schema:
        pt, nt = kind(f.type)
        columns.append({"name": f.name, "field_name": f.name, "pandas_type": pt, "numpy_type": nt, "metadata": None})
    meta = {"index_columns": list(index), "column_indexes": [], "columns": columns, "creator":
            {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    return json.dumps(meta).encode()


def _parquet_bytes(columns: dict[str, list], index: Sequence[str] = ()) -> bytes:
    table = pa.table(columns)
    if index:
        table = table.replace_schema_metadata({b"pandas": _pandas_metadata(table, index)})
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def _zip_write(zf: zipfile.ZipFile, name: str, data: bytes, compress: bool) -> None:
    info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
    info.compress_type = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    info.external_attr = 0o644 << 16
    zf.writestr(info, data)


# ------------------------------------------------------------------------------------------ the clip


@dataclass(frozen=True)
class ClipSpec:
    clip_id: str
    scene: SceneSpec
    duration_us: int
    start_ns: int  # scene time of the clip's t = 0


def camera_timestamps(cam: CameraSpec, duration_us: int) -> np.ndarray:
    """Clip-relative microsecond timestamps of one camera's frames: the 30 fps clock plus its own offset."""
    n = int(duration_us * VIDEO_FPS // 1_000_000) + 1
    return (np.round(np.arange(n) * (1e6 / VIDEO_FPS)).astype(np.int64) + CAMERA_CLOCK_START_US
            + int(cam.time_offset_ns) // 1000)


def egomotion_table(clip: ClipSpec, first_us: int, last_us: int) -> dict[str, list]:
    """anchor <- rig poses at EGOMOTION_HZ from clip time 0 to last_us + 20 ms (first_us must be after 0),
    velocity and acceleration (anchor frame, central differences), curvature (yaw rate / speed)."""
    step = int(round(1e6 / EGOMOTION_HZ))
    if first_us <= 0:
        raise ValueError("camera frames must start after the clip's first egomotion sample (t = 0)")
    ts = np.arange(0, last_us + 20_000 + step, step, dtype=np.int64)
    T = np.stack([clip.scene.trajectory.T_world_ego_at_ns(clip.start_ns + int(t) * 1000) for t in ts])
    T_anchor = invert_T(T[0]) @ T
    pos = T_anchor[:, :3, 3]
    dt = step * 1e-6
    vel = np.gradient(pos, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)
    yaw = np.unwrap(np.arctan2(T_anchor[:, 1, 0], T_anchor[:, 0, 0]))
    speed = np.linalg.norm(vel, axis=1)
    curv = np.where(speed > 0.1, np.gradient(yaw, dt) / np.maximum(speed, 0.1), 0.0)
    q = np.stack([R_to_quat_xyzw(R) for R in T_anchor[:, :3, :3]])
    cols = {"timestamp": ts.tolist()}
    for k, name in enumerate(("qx", "qy", "qz", "qw")):
        cols[name] = q[:, k].tolist()
    for k, name in enumerate("xyz"):
        cols[name] = pos[:, k].tolist()
    for k, name in enumerate(("vx", "vy", "vz")):
        cols[name] = vel[:, k].tolist()
    for k, name in enumerate(("ax", "ay", "az")):
        cols[name] = acc[:, k].tolist()
    cols["curvature"] = curv.tolist()
    return cols


def features_csv(cameras: Sequence[str]) -> str:
    rows = [FEATURE_CSV_HEADER]

    def row(feature, directory, chunk_path, members):
        rows.append(",".join([feature, directory, chunk_path,
                              '"' + json.dumps(members).replace('"', '""') + '"' if members else ""]))

    for cam in cameras:
        row(cam, "camera", f"camera/{cam}/{cam}.chunk_{{chunk_id:04d}}.zip",
            {"video": f"{{clip_id}}.{cam}.mp4", "frame_timestamps": f"{{clip_id}}.{cam}.timestamps.parquet"})
    row("egomotion", "labels", "labels/egomotion/egomotion.chunk_{chunk_id:04d}.zip",
        {"egomotion": "{clip_id}.egomotion.parquet"})
    for kind in ("camera_intrinsics", "sensor_extrinsics"):
        row(kind, "calibration", f"calibration/{kind}/{kind}.chunk_{{chunk_id:04d}}.parquet", None)
    return "\n".join(rows) + "\n"


def write_physical_ai_av(out_dir: str | Path, clips: Sequence[tuple[str, int]] = (("clip-0000", 0),),
                         duration_s: float = 0.8, image_hw: tuple[int, int] = (54, 96),
                         cameras: Sequence[str] | None = None, crf: int = 18, gop: int = 15,
                         scene_for: dict[str, SceneSpec] | None = None, render=None,
                         bit_rate: int | None = None) -> dict:
    """Write clips (clip id, scene seed) of `duration_s` into `out_dir` in the dataset's layout (module
    docstring), all in chunk 0. image_hw (H, W) must be even (yuv420p). Returns a summary (clips, cameras,
    frames per camera, bytes). `scene_for`: clip id -> SceneSpec to use instead of the seed's. `render`:
    (ClipSpec, CameraSpec, Lens, clip_us) -> (H, W, 3) uint8 RGB instead of ray-casting each frame (the
    throughput benchmark's 1920x1080 frames); `bit_rate` (bits/s): H.264 at that average rate instead of `crf`."""
    out = Path(out_dir)
    H, W = int(image_hw[0]), int(image_hw[1])
    if H % 2 or W % 2:
        raise ValueError(f"image size {H}x{W}: H.264 4:2:0 needs even sizes")
    rig = [c for c in PAI_RIG if cameras is None or c.name in cameras]
    duration_us = int(round(duration_s * 1e6))
    specs = []
    for clip_id, seed in clips:
        scene = (scene_for or {}).get(clip_id) or make_scene(int(seed), clip_id)
        specs.append(ClipSpec(clip_id, scene, duration_us, scene.base_timestamp_ns))
    lenses = {c.name: lens_for(c, (H, W)) for c in rig}
    out.mkdir(parents=True, exist_ok=True)
    (out / "features.csv").write_text(features_csv([c.name for c in rig]))
    ids = [c.clip_id for c in specs]
    (out / "clip_index.parquet").write_bytes(_parquet_bytes(
        {"clip_id": ids, "chunk": [CHUNK] * len(ids), "split": ["train"] * len(ids), "clip_is_valid": [True] * len(ids)},
        index=["clip_id"]))
    presence = {"clip_id": ids, **{c.name: [True] * len(ids) for c in rig}, "egomotion": [True] * len(ids)}
    (out / "metadata").mkdir(exist_ok=True)
    (out / "metadata" / "feature_presence.parquet").write_bytes(_parquet_bytes(presence, index=["clip_id"]))

    frames = {}
    with tempfile.TemporaryDirectory(prefix=".tritool-tmp-mp4-", dir=out) as tmp:
        for cam in rig:
            folder = out / "camera" / cam.name
            folder.mkdir(parents=True, exist_ok=True)
            with zipfile.ZipFile(folder / f"{cam.name}.chunk_{CHUNK:04d}.zip", "w") as zf:
                for clip in specs:
                    ts = camera_timestamps(cam, clip.duration_us)
                    mp4 = Path(tmp) / f"{clip.clip_id}.{cam.name}.mp4"
                    images = (render_ftheta(clip.scene, cam, lenses[cam.name], int(t), clip.start_ns) if render is None
                              else render(clip, cam, lenses[cam.name], int(t)) for t in ts)
                    # a constant-rate stream as a camera's encoder writes it (FFmpeg's MP4 time base for 30 fps,
                    # 512 ticks a frame: the devkit's reader assumes constant rate); the times are the table's
                    write_mp4(mp4, images, [k * MP4_TICKS_PER_FRAME for k in range(len(ts))], fps=VIDEO_FPS, crf=crf,
                              gop=gop, time_base=MP4_TIME_BASE, bit_rate=bit_rate)
                    _zip_write(zf, f"{clip.clip_id}.{cam.name}.mp4", mp4.read_bytes(), compress=False)
                    _zip_write(zf, f"{clip.clip_id}.{cam.name}.timestamps.parquet",
                               _parquet_bytes({"timestamp": ts.tolist()}), compress=True)
                    frames[cam.name] = len(ts)
    (out / "labels" / "egomotion").mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(out / "labels" / "egomotion" / f"egomotion.chunk_{CHUNK:04d}.zip", "w") as zf:
        for clip in specs:
            all_ts = np.concatenate([camera_timestamps(c, clip.duration_us) for c in rig])
            _zip_write(zf, f"{clip.clip_id}.egomotion.parquet",
                       _parquet_bytes(egomotion_table(clip, int(all_ts.min()), int(all_ts.max()))), compress=True)
    calib = out / "calibration"
    intr = {"clip_id": [], "camera_name": [], "width": [], "height": [], "cx": [], "cy": [],
            **{f"bw_poly_{i}": [] for i in range(5)}, **{f"fw_poly_{i}": [] for i in range(5)}}
    extr = {"clip_id": [], "sensor_name": [], "qx": [], "qy": [], "qz": [], "qw": [], "x": [], "y": [], "z": []}
    for clip in specs:
        for cam in rig:
            lens = lenses[cam.name]
            for k, v in (("clip_id", clip.clip_id), ("camera_name", cam.name), ("width", lens.width),
                         ("height", lens.height), ("cx", lens.cx), ("cy", lens.cy)):
                intr[k].append(v)
            for i in range(5):
                intr[f"bw_poly_{i}"].append(lens.bw_poly[i])
                intr[f"fw_poly_{i}"].append(lens.fw_poly[i])
            q = R_to_quat_xyzw(cam.T_ego_cam[:3, :3])
            for k, v in zip(("clip_id", "sensor_name", "qx", "qy", "qz", "qw", "x", "y", "z"),
                            (clip.clip_id, cam.name, *q.tolist(), *cam.T_ego_cam[:3, 3].tolist())):
                extr[k].append(v)
    for kind, cols, index in (("camera_intrinsics", intr, ["clip_id", "camera_name"]),
                              ("sensor_extrinsics", extr, ["clip_id", "sensor_name"])):
        (calib / kind).mkdir(parents=True, exist_ok=True)
        (calib / kind / f"{kind}.chunk_{CHUNK:04d}.parquet").write_bytes(_parquet_bytes(cols, index))
    files = sorted(p for p in out.rglob("*") if p.is_file())
    return {"path": str(out), "clips": ids, "cameras": [c.name for c in rig], "frames_per_camera": frames,
            "image_hw": [H, W], "files": len(files), "bytes": sum(p.stat().st_size for p in files)}



SAMPLE_CLIPS = (("synth-clip-0000", 0), ("synth-clip-0001", 1))
SAMPLE_DURATION_S = 1.0
SAMPLE_IMAGE_HW = (72, 128)


def write_physical_ai_av_sample(out_dir: str | Path, seed: int = 0) -> dict:
    """`tritool sample-data --scenario physical-ai-av`: SAMPLE_CLIPS (scene seeds offset by `seed`) of
    SAMPLE_DURATION_S at SAMPLE_IMAGE_HW into `<out_dir>/physical_ai_av/`, written beside it under a temporary
    name and renamed when complete; an existing folder is replaced only if `sample-data` wrote it."""
    import shutil

    from .generate import _MARKER, _clear_ours

    out_dir = Path(out_dir)
    target = out_dir / "physical_ai_av"
    tmp = out_dir / ".tritool-tmp-physical_ai_av"
    _clear_ours(target)  # refuses a folder someone else wrote, before any work
    if tmp.exists():
        shutil.rmtree(tmp)
    clips = [(name, s + int(seed)) for name, s in SAMPLE_CLIPS]
    summary = write_physical_ai_av(tmp, clips=clips, duration_s=SAMPLE_DURATION_S, image_hw=SAMPLE_IMAGE_HW)
    (tmp / _MARKER).write_text(json.dumps({"clips": [list(c) for c in clips]}, sort_keys=True) + "\n")
    tmp.rename(target)
    summary["path"] = str(target)
    return summary
