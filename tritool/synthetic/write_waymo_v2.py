"""Write tritool Frames in Waymo v2 Parquet component layout (tests and sample data).

    <out_dir>/camera_image/<segment>.parquet        one row per (frame, camera)
    <out_dir>/camera_calibration/<segment>.parquet  one row per camera (first frame's calibration)
    <out_dir>/vehicle_pose/<segment>.parquet        one row per frame

Column names follow Waymo's v2 format (`key.*` + `[Component].field`). The OpenCV camera is converted
back to Waymo camera axes (extrinsic = T_ego_cam @ inv(T_WAYMOCAM_CVCAM)). Transforms are written as
float64 lists so a round trip is exact (the real v2 files store the vehicle pose as float32[16]:
`float32_poses=True` writes that). Timestamps are stored in microseconds (frames) and double seconds
(camera pose_timestamp): give microsecond timestamps for an exact round trip.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tritool.atomic import atomic_path
from tritool.data.frame import Frame
from tritool.synthetic.write_waymo_v1 import camera_id_map, shutter_fields, waymo_extrinsic, waymo_intrinsic
from tritool.data.sources.waymo.v1 import ROLLING_SHUTTER

_SHUTTER_IDS = {v: k for k, v in ROLLING_SHUTTER.items()}
IMG = "[CameraImageComponent]"
CAL = "[CameraCalibrationComponent]"
POSE = "[VehiclePoseComponent]"
INTRINSIC_FIELDS = ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")


def _write(table: pa.Table, path: Path, row_group_size: int | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        # JPEG column: no dictionary and small pages. pyarrow would otherwise put every image of a row group
        # in one dictionary page (or one data page: it checks the page size every `write_batch_size` rows),
        # which any reader must then hold in memory at once.
        dict_cols = [c for c in table.column_names if not c.endswith(".image")]
        pq.write_table(table, tmp, row_group_size=row_group_size, use_dictionary=dict_cols, write_batch_size=4)


def write_waymo_v2(frames: list[Frame], out_dir: str | Path, segment: str | None = None,
                   camera_ids: dict[str, int] | None = None, float32_poses: bool = False,
                   row_group_size: int | None = 8) -> Path:
    """Write one segment; returns out_dir. `row_group_size` rows per camera_image row group."""
    if not frames:
        raise ValueError("no frames to write")
    out_dir = Path(out_dir)
    seg = segment or frames[0].scene
    ids = camera_id_map(frames, camera_ids)
    mat = pa.list_(pa.float32(), 16) if float32_poses else pa.list_(pa.float64())

    def flat(T):
        return np.asarray(T, dtype=np.float64).reshape(-1).tolist()

    rows = {k: [] for k in ("ts", "cam", "image", "pose", "pose_ts", "shutter", "trigger", "readout")}
    for f in frames:
        for c in f.cameras:
            if c.image_format.startswith("raw:"):
                raise ValueError(f"camera {c.name}: Waymo stores JPEG, not {c.image_format}")
            extra = shutter_fields(c)
            rows["ts"].append(int(f.timestamp_ns) // 1000)
            rows["cam"].append(ids[c.name])
            rows["image"].append(bytes(c.image_bytes))
            rows["pose"].append(flat(c.T_world_ego if c.T_world_ego is not None else f.T_world_ego))
            rows["pose_ts"].append(int(c.timestamp_ns) / 1e9)
            rows["shutter"].append(extra.get("shutter"))
            rows["trigger"].append(extra.get("camera_trigger_time"))
            rows["readout"].append(extra.get("camera_readout_done_time"))
    n = len(rows["ts"])
    image = pa.table({
        "key.segment_context_name": pa.array([seg] * n, pa.string()),
        "key.frame_timestamp_micros": pa.array(rows["ts"], pa.int64()),
        "key.camera_name": pa.array(rows["cam"], pa.int8()),
        f"{IMG}.image": pa.array(rows["image"], pa.binary()),
        f"{IMG}.pose.transform": pa.array(rows["pose"], pa.list_(pa.float64())),
        **{f"{IMG}.velocity.{k}_velocity.{a}": pa.array([0.0] * n, pa.float64())
           for k in ("linear", "angular") for a in "xyz"},
        f"{IMG}.pose_timestamp": pa.array(rows["pose_ts"], pa.float64()),
        f"{IMG}.rolling_shutter_params.shutter": pa.array(rows["shutter"], pa.float64()),
        f"{IMG}.rolling_shutter_params.camera_trigger_time": pa.array(rows["trigger"], pa.float64()),
        f"{IMG}.rolling_shutter_params.camera_readout_done_time": pa.array(rows["readout"], pa.float64()),
    })
    cams = sorted(frames[0].cameras, key=lambda c: ids[c.name])
    intr = [waymo_intrinsic(c) for c in cams]
    calib = pa.table({
        "key.segment_context_name": pa.array([seg] * len(cams), pa.string()),
        "key.camera_name": pa.array([ids[c.name] for c in cams], pa.int8()),
        **{f"{CAL}.intrinsic.{k}": pa.array([v[i] for v in intr], pa.float64())
           for i, k in enumerate(INTRINSIC_FIELDS)},
        f"{CAL}.extrinsic.transform": pa.array([waymo_extrinsic(c.T_ego_cam) for c in cams], pa.list_(pa.float64())),
        f"{CAL}.width": pa.array([int(c.width) for c in cams], pa.int32()),
        f"{CAL}.height": pa.array([int(c.height) for c in cams], pa.int32()),
        f"{CAL}.rolling_shutter_direction": pa.array(
            [_SHUTTER_IDS.get(shutter_fields(c).get("rolling_shutter_direction"), 0) for c in cams], pa.int8()),
    })
    pose = pa.table({
        "key.segment_context_name": pa.array([seg] * len(frames), pa.string()),
        "key.frame_timestamp_micros": pa.array([int(f.timestamp_ns) // 1000 for f in frames], pa.int64()),
        f"{POSE}.world_from_vehicle.transform": pa.array([flat(f.T_world_ego) for f in frames], mat),
    })
    _write(image, out_dir / "camera_image" / f"{seg}.parquet", row_group_size)
    _write(calib, out_dir / "camera_calibration" / f"{seg}.parquet")
    _write(pose, out_dir / "vehicle_pose" / f"{seg}.parquet")
    return out_dir
