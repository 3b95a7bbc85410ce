"""Write tritool Frames as a Waymo v1 TFRecord of `Frame` protobufs (tests and sample data).

Inverse of `WaymoV1Source`: extrinsic = T_ego_cam @ inv(T_WAYMOCAM_CVCAM) (Waymo camera axes),
intrinsic = [fx, fy, cx, cy, k1, k2, p1, p2, k3] (K skew is not representable), pose_timestamp = camera
time in seconds (read back rounded to the microsecond: give microsecond timestamps for an exact round
trip). Camera names must be Waymo's (FRONT, FRONT_LEFT, FRONT_RIGHT, SIDE_LEFT, SIDE_RIGHT) or be given
ids with `camera_ids`. Rolling-shutter fields found in CameraImage.extra_json are written back.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.sources.waymo.tfrecord import write_records
from tritool.data.sources.waymo.v1 import CAMERA_IDS, ROLLING_SHUTTER, message_classes
from tritool.geometry.camera import T_WAYMOCAM_CVCAM
from tritool.geometry.se3 import invert_T

_SHUTTER_IDS = {v: k for k, v in ROLLING_SHUTTER.items()}


def camera_id_map(frames: list[Frame], camera_ids: dict[str, int] | None = None) -> dict[str, int]:
    """Camera name -> Waymo CameraName id: Waymo names keep theirs, others need `camera_ids`."""
    ids = dict(CAMERA_IDS)
    ids.update(camera_ids or {})
    names = {c.name for f in frames for c in f.cameras}
    unknown = sorted(names - set(ids))
    if unknown:
        raise ValueError(f"cameras {unknown} have no Waymo camera id; pass camera_ids={{name: id}} "
                         f"(Waymo names: {list(CAMERA_IDS)})")
    return {n: int(ids[n]) for n in names}


def waymo_intrinsic(cam: CameraImage) -> list[float]:
    K = np.asarray(cam.K, dtype=np.float64)
    if abs(K[0, 1]) > 1e-12:
        raise ValueError(f"camera {cam.name}: K has skew {K[0, 1]}, which Waymo intrinsics cannot hold")
    d = np.zeros(5)
    if cam.distortion_model == "plumb_bob":
        dist = np.asarray(cam.distortion, dtype=np.float64).reshape(-1)
        d[: min(5, dist.size)] = dist[:5]
    elif cam.distortion_model != "none":
        raise ValueError(f"camera {cam.name}: distortion model {cam.distortion_model!r} is not Waymo's (plumb_bob)")
    return [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d.tolist()]


def waymo_extrinsic(T_ego_cam) -> list[float]:
    """vehicle <- Waymo-axes camera, row-major 16."""
    return (np.asarray(T_ego_cam, dtype=np.float64) @ invert_T(T_WAYMOCAM_CVCAM)).reshape(-1).tolist()


def shutter_fields(cam: CameraImage) -> dict:
    try:
        extra = json.loads(cam.extra_json or "{}")
    except json.JSONDecodeError:
        return {}
    return extra if isinstance(extra, dict) else {}


def frame_message(frame: Frame, ids: dict[str, int], scene: str | None = None):
    M = message_classes()
    msg = M["Frame"]()
    msg.context.name = scene or frame.scene
    msg.timestamp_micros = int(frame.timestamp_ns) // 1000
    msg.pose.transform.extend(np.asarray(frame.T_world_ego, dtype=np.float64).reshape(-1).tolist())
    for cam in frame.cameras:
        extra = shutter_fields(cam)
        cal = msg.context.camera_calibrations.add()
        cal.name = ids[cam.name]
        cal.intrinsic.extend(waymo_intrinsic(cam))
        cal.extrinsic.transform.extend(waymo_extrinsic(cam.T_ego_cam))
        cal.width, cal.height = int(cam.width), int(cam.height)
        if "rolling_shutter_direction" in extra:
            cal.rolling_shutter_direction = _SHUTTER_IDS.get(extra["rolling_shutter_direction"], 0)
        img = msg.images.add()
        img.name = ids[cam.name]
        img.image = bytes(cam.image_bytes)
        T = cam.T_world_ego if cam.T_world_ego is not None else frame.T_world_ego
        img.pose.transform.extend(np.asarray(T, dtype=np.float64).reshape(-1).tolist())
        img.pose_timestamp = int(cam.timestamp_ns) / 1e9
        for k in ("shutter", "camera_trigger_time", "camera_readout_done_time"):
            if k in extra:
                setattr(img, k, float(extra[k]))
        for k, v in (extra.get("velocity") or {}).items():
            setattr(img.velocity, k, float(v))
    return msg


def write_waymo_v1_tfrecord(frames: list[Frame], path: str | Path, camera_ids: dict[str, int] | None = None,
                            scene: str | None = None) -> Path:
    """One Frame record per frame, in order; context (name + calibrations) repeated in every frame."""
    if not frames:
        raise ValueError("no frames to write")
    for f in frames:
        for c in f.cameras:
            if c.image_format.startswith("raw:"):
                raise ValueError(f"camera {c.name}: Waymo stores JPEG, not {c.image_format}")
    ids = camera_id_map(frames, camera_ids)
    path = Path(path)
    write_records(path, (frame_message(f, ids, scene).SerializeToString() for f in frames))
    return path
