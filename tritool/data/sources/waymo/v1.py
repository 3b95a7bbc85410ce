"""Waymo Open Dataset v1: `Frame` protobufs in TFRecord files, read without TensorFlow.

The message classes are built at runtime (descriptor_pb2 + message_factory) from the subset of Waymo's
public `waymo_open_dataset/dataset.proto` (proto2) that camera ingest needs. Field numbers (checked
against the real `pvps_data_one_frame.tfrecord` by a wire-level dump, see tests/data/test_waymo.py):

    Frame:             context = 1, timestamp_micros = 2 (int64), pose = 3 (Transform), images = 4
    Context:           name = 1, camera_calibrations = 2
    CameraCalibration: name = 1, intrinsic = 2 (repeated double, unpacked), extrinsic = 3 (Transform),
                       width = 4, height = 5, rolling_shutter_direction = 6
    CameraImage:       name = 1, image = 2 (JPEG bytes), pose = 3, velocity = 4, pose_timestamp = 5,
                       shutter = 6, camera_trigger_time = 7, camera_readout_done_time = 8
    Transform:         transform = 1 (repeated double, 16, row-major)
    Velocity:          v_x, v_y, v_z = 1, 2, 3 (float); w_x, w_y, w_z = 4, 5, 6 (double)

Enums (CameraName.Name, RollingShutterReadOutDirection) are declared as int32 (same varint on the
wire), so an unknown value never lands in unknown fields. Everything else in a Frame (lidar, labels,
segmentation) is skipped by the parser.

Conventions: extrinsic = vehicle <- camera in Waymo camera axes (x fwd, y left, z up), so
T_ego_cam = extrinsic @ T_WAYMOCAM_CVCAM. intrinsic = [f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3] ->
K + plumb_bob [k1, k2, p1, p2, k3] (kept as given, no pixel-centre shift). Frame T_world_ego = frame.pose
at timestamp_micros; each camera's T_world_ego = image.pose at image.pose_timestamp (seconds, double;
stored rounded to the microsecond). Rolling-shutter metadata goes to CameraImage.extra_json.
One unit per TFRecord file; scene = context.name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Iterator

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import sniff_format
from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.data.sources.options import SourceOptions, option
from tritool.data.sources.waymo.tfrecord import scan_records
from tritool.errors import TritoolError
from tritool.geometry.camera import T_WAYMOCAM_CVCAM, make_K

CAMERA_NAMES = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT"}
CAMERA_IDS = {v: k for k, v in CAMERA_NAMES.items()}
ROLLING_SHUTTER = {0: "UNKNOWN", 1: "TOP_TO_BOTTOM", 2: "LEFT_TO_RIGHT", 3: "BOTTOM_TO_TOP", 4: "RIGHT_TO_LEFT",
                   5: "GLOBAL_SHUTTER"}
SUFFIXES = (".tfrecord", ".tfrecords")

# (message, [(field, number, type, label, type_name)]); label 1 = optional, 3 = repeated.
_D, _F, _I32, _I64, _B, _S, _M = 1, 2, 5, 3, 12, 9, 11  # FieldDescriptorProto.Type values
_PROTO = [
    ("Transform", [("transform", 1, _D, 3, None)]),
    ("Velocity", [("v_x", 1, _F, 1, None), ("v_y", 2, _F, 1, None), ("v_z", 3, _F, 1, None),
                  ("w_x", 4, _D, 1, None), ("w_y", 5, _D, 1, None), ("w_z", 6, _D, 1, None)]),
    ("CameraCalibration", [("name", 1, _I32, 1, None), ("intrinsic", 2, _D, 3, None),
                           ("extrinsic", 3, _M, 1, "Transform"), ("width", 4, _I32, 1, None),
                           ("height", 5, _I32, 1, None), ("rolling_shutter_direction", 6, _I32, 1, None)]),
    ("Context", [("name", 1, _S, 1, None), ("camera_calibrations", 2, _M, 3, "CameraCalibration")]),
    ("CameraImage", [("name", 1, _I32, 1, None), ("image", 2, _B, 1, None), ("pose", 3, _M, 1, "Transform"),
                     ("velocity", 4, _M, 1, "Velocity"), ("pose_timestamp", 5, _D, 1, None),
                     ("shutter", 6, _D, 1, None), ("camera_trigger_time", 7, _D, 1, None),
                     ("camera_readout_done_time", 8, _D, 1, None)]),
    ("Frame", [("context", 1, _M, 1, "Context"), ("timestamp_micros", 2, _I64, 1, None),
               ("pose", 3, _M, 1, "Transform"), ("images", 4, _M, 3, "CameraImage")]),
]
PACKAGE = "waymo.open_dataset"


@lru_cache(maxsize=1)
def message_classes() -> dict:
    """name -> protobuf message class for the subset above (built once per process)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fdp = descriptor_pb2.FileDescriptorProto(name="tritool_waymo_subset.proto", package=PACKAGE, syntax="proto2")
    for msg_name, fields in _PROTO:
        m = fdp.message_type.add(name=msg_name)
        for name, number, ftype, label, type_name in fields:
            f = m.field.add(name=name, number=number, type=ftype, label=label)
            if type_name:
                f.type_name = f".{PACKAGE}.{type_name}"
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
            for name, _ in _PROTO}


def parse_frame(payload: bytes):
    from google.protobuf.message import DecodeError

    msg = message_classes()["Frame"]()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, RuntimeError, ValueError) as e:
        raise TritoolError(f"not a Waymo Frame protobuf ({e})") from None
    return msg


def _mat4(transform_msg, what: str) -> np.ndarray:
    vals = list(transform_msg.transform)
    if len(vals) != 16:
        raise TritoolError(f"{what} has {len(vals)} values, expected 16 (row-major 4x4)")
    return np.asarray(vals, dtype=np.float64).reshape(4, 4)


def camera_name(cam_id: int) -> str:
    return CAMERA_NAMES.get(int(cam_id), f"CAMERA_{int(cam_id)}")


def intrinsic_to_K(intrinsic) -> tuple[np.ndarray, np.ndarray]:
    """Waymo [f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3] -> K (3, 3), plumb_bob [k1, k2, p1, p2, k3]."""
    v = np.asarray(list(intrinsic), dtype=np.float64)
    if v.shape != (9,):
        raise TritoolError(f"intrinsic has {v.size} values, expected 9 [f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3]")
    return make_K(v[0], v[1], v[2], v[3]), v[4:9].copy()


def calibration_extra(direction: int | None) -> dict:
    if direction is None:
        return {}
    return {"rolling_shutter_direction": ROLLING_SHUTTER.get(int(direction), str(int(direction)))}


def seconds_to_ns_us(t_s: float) -> int:
    """Waymo double seconds -> int ns, rounded to the microsecond (doubles near 1.5e9 s resolve ~0.24 us)."""
    return int(round(float(t_s) * 1e6)) * 1000


@dataclass(frozen=True)
class WaymoV1Options(SourceOptions):
    """scenes: segment names (files whose name contains one are read)."""

    cameras: tuple[str, ...] | None = option(None, cli="--cameras", help="camera names to keep (default all five)")
    verify_crc: bool = option(True, help="check each record's CRC-32C")

    def check(self) -> None:
        check_camera_names(self.cameras)


def check_camera_names(cameras: tuple[str, ...] | None) -> None:
    """--cameras names Waymo cameras only."""
    unknown = sorted(set(cameras or ()) - set(CAMERA_IDS))
    if unknown:
        raise TritoolError(f"unknown Waymo camera(s) {unknown}; names are {list(CAMERA_IDS)}")


class WaymoV1Source(Source):
    """Options: WaymoV1Options."""

    format = "waymo-v1"
    Options = WaymoV1Options

    def __init__(self, path: Path, options: WaymoV1Options | None = None):
        super().__init__(path, options)
        self.camera_filter = list(self.options.cameras) if self.options.cameras else None
        self.scene_filter = list(self.options.scenes) if self.options.scenes else None
        self.verify_crc = self.options.verify_crc

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        if path.is_file():
            return _is_tfrecord(path)
        if not path.is_dir():
            return False
        # cheap: this folder and its children only (units() searches the whole tree)
        return any(p.is_file() and _is_tfrecord(p) for pat in ("*", "*/*") for p in path.glob(pat))

    def _files(self) -> list[Path]:
        if self.path.is_file():
            return [self.path]
        return _files(self.path)

    def units(self) -> list[Unit]:
        out = []
        for f in self._files():
            uid = f.name if self.path.is_file() else str(f.relative_to(self.path))
            out.append(Unit(id=uid, files=(str(f),)))
        if self.scene_filter:  # Waymo files are named segment-<context.name>_with_camera_labels.tfrecord
            keep = [u for u in out if any(s in Path(u.id).name for s in self.scene_filter)]
            unknown = [s for s in self.scene_filter if not any(s in Path(u.id).name for u in out)]
            if unknown:
                raise TritoolError(f"no TFRecord file name contains scene(s) {unknown}", self.path)
            out = keep
        return out

    def describe(self) -> dict:
        return {
            "format": self.format,
            "path": str(self.path),
            "cameras": self.camera_filter or list(CAMERA_IDS),
            "conventions": "T_ego_cam = extrinsic @ T_WAYMOCAM_CVCAM; camera timestamp = image.pose_timestamp (us)",
        }

    def frames(self, unit: Unit) -> Iterator[Frame | BadRecord]:
        path = Path(unit.files[0])
        dropped: set[str] = set()
        calib_cache: dict[int, object] = {}
        index = 0
        for rec_index, offset, payload, problem in scan_records(path, verify=self.verify_crc):
            where = f"{path} record {rec_index} (byte {offset})"
            if problem is not None:
                yield BadRecord(where, problem)
                continue  # scan_records stops by itself when the framing is lost
            try:
                items = list(self._frame(parse_frame(payload), index, where, calib_cache, dropped))
            except TritoolError as e:
                yield BadRecord(where, e.message)
                continue
            for item in items:
                if isinstance(item, Frame):
                    index += 1
                yield item

    def _frame(self, msg, index: int, where: str, calib_cache: dict, dropped: set):
        missing = [f for f in ("context", "timestamp_micros", "pose") if not msg.HasField(f)]
        if not msg.context.name:
            missing.append("context.name")
        if missing:
            raise TritoolError(f"Frame is missing required field(s) {missing}")
        for c in msg.context.camera_calibrations:
            calib_cache[int(c.name)] = c  # frames normally repeat the context; keep the last seen
        T_world_ego = _mat4(msg.pose, "Frame.pose")
        ts_ns = int(msg.timestamp_micros) * 1000
        cams = []
        for img in sorted(msg.images, key=lambda i: int(i.name)):
            name = camera_name(img.name)
            if (self.camera_filter and name not in self.camera_filter) or name in dropped:
                continue
            cal = calib_cache.get(int(img.name))
            if cal is None:
                dropped.add(name)
                yield BadRecord(f"{where} camera {name}",
                                "image has no camera_calibration in Frame.context: camera dropped from this file")
                continue
            cams.append(self._camera(img, cal, name, ts_ns, where))
        if not cams:
            raise TritoolError("Frame has no usable camera images")
        yield Frame(scene=msg.context.name, frame_index=index, timestamp_ns=ts_ns, T_world_ego=T_world_ego,
                    cameras=cams, source_ref=where)

    @staticmethod
    def _camera(img, cal, name: str, frame_ts_ns: int, where: str) -> CameraImage:
        if not img.HasField("image") or not img.image:
            raise TritoolError(f"camera {name}: CameraImage.image is empty")
        if not cal.HasField("extrinsic") or not cal.width or not cal.height:
            raise TritoolError(f"camera {name}: calibration lacks extrinsic/width/height")
        K, dist = intrinsic_to_K(cal.intrinsic)
        T_ego_cam = _mat4(cal.extrinsic, f"camera {name} extrinsic") @ T_WAYMOCAM_CVCAM
        extra = calibration_extra(cal.rolling_shutter_direction if cal.HasField("rolling_shutter_direction") else None)
        for f in ("pose_timestamp", "shutter", "camera_trigger_time", "camera_readout_done_time"):
            if img.HasField(f):
                extra[f] = getattr(img, f)
        if img.HasField("velocity"):
            v = img.velocity
            extra["velocity"] = {k: getattr(v, k) for k in ("v_x", "v_y", "v_z", "w_x", "w_y", "w_z")}
        data = bytes(img.image)
        return CameraImage(
            name=name,
            timestamp_ns=seconds_to_ns_us(img.pose_timestamp) if img.HasField("pose_timestamp") else frame_ts_ns,
            image_bytes=data,
            image_format=sniff_format(data) or "jpeg",
            width=int(cal.width),
            height=int(cal.height),
            K=K,
            T_ego_cam=T_ego_cam,
            distortion_model="plumb_bob",
            distortion=dist,
            T_world_ego=_mat4(img.pose, f"camera {name} pose") if img.HasField("pose") else None,
            extra_json=json.dumps(extra, sort_keys=True),
            source_ref=f"{where} camera {name}",
        )


def _is_tfrecord(p: Path) -> bool:
    return p.suffix in SUFFIXES or ".tfrecord" in p.name


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and _is_tfrecord(p))
