"""MCAP logs (Foxglove protobuf / JSON schemas, ROS 2 CDR messages) -> multi-camera frames.

Read with the `mcap` library's summary and records (indexed files: chunk by chunk in log-time order through
`mcap_read.iter_indexed`, chunk CRCs checked; files without a summary: its `NonSeekingReader`) and its
decoders (`mcap_protobuf.decoder.DecoderFactory`, `mcap_ros2.decoder.DecoderFactory`; JSON via `json`).
Only the camera, calibration and TF topics are decoded; every other topic is skipped undecoded.

Schemas read:
  images        foxglove.CompressedImage, foxglove.RawImage, sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image
  calibration   foxglove.CameraCalibration (K row-major 9, D, distortion_model, width, height, frame_id),
                sensor_msgs/msg/CameraInfo (k, d, distortion_model, width, height)
  transforms    foxglove.FrameTransform, foxglove.FrameTransforms, tf2_msgs/msg/TFMessage, on any topic;
                topics named `.../tf_static` (or listed in `static_tf_topics`) hold static edges.
                Edges are parent <- child, translation + quaternion **x, y, z, w** (see tf_tree.py).

Conventions (SPEC §1):
  * Camera frames are taken to be OpenCV optical frames (x right, y down, z forward), the ROS
    `*_optical_frame` convention (REP 103/105), so T_ego_cam = TF(vehicle_frame <- camera frame_id).
    With `camera_axes="flu"` (frame x forward, y left, z up, e.g. a `camera_link` body frame) the adapter
    appends T_WAYMOCAM_CVCAM (same axes as Waymo cameras).
  * T_world_ego = TF(world_frame <- vehicle_frame) at each image's own stamp (and at the frame timestamp
    for Frame.T_world_ego). world_frame defaults to the first of map / world / odom connected to the vehicle
    frame; with none, T_world_ego is identity, camera poses are None, and describe() says so.
  * Image and transform times are the message stamps (Foxglove `timestamp`, ROS `header.stamp`); a zero
    stamp falls back to the log time (counted in describe()).
  * Compressed images (JPEG/PNG) pass through unchanged; raw images are converted to `raw:rgb8`
    (rgb8, bgr8, rgba8, bgra8, mono8, mono16, 8UC1, 8UC3, 16UC1, bayer_*8, uyvy/yuv422, yuyv/yuv422_yuy2).
  * K and D are taken as given (the image the calibration describes); P/R are not applied.

Topic -> camera: every image topic is a camera (except topics with `depth` in their name, e.g.
image_transport `compressedDepth`: listed as ignored unless named in camera_map), named after its topic
without the trailing `image*` / `compressed` parts (`/CAM_FRONT/image_rect_compressed` -> `CAM_FRONT`);
`camera_map={topic: name}`
overrides (and selects: only the topics it lists). Each image topic takes the calibration topic sharing
the longest topic prefix (`/CAM_FRONT/camera_info`), else the one whose frame_id matches the images'
(`calibration_topics={image_topic: calib_topic}` overrides).

Frames: images of different cameras whose stamps lie within `sync_tolerance_ms` (default 50: half a 10 Hz frame period; real rigs spread their shutters over ~45 ms) of a frame's
first image form one frame; the frame timestamp is the earliest image stamp. Frames missing a camera are
dropped and counted (describe(): per-camera `unpaired`), not reported as bad records: cameras start and
stop at slightly different times and drop single images. BadRecords are: undecodable or invalid messages,
a camera that cannot be used (no calibration, unsupported encoding, frame id not connected to the vehicle
frame: reported once, camera left out of the unit's rig), a frame whose transforms cannot be looked up,
and a truncated or corrupt file (frames before the damage are kept under --skip-bad).

Memory: messages stream in log-time order; only images within `lookahead_s` (default 1.0 s) of the newest
image stamp are held (plus up to `tf_wait_s` while waiting for the transform to the frame's time), capped at
`max_pending_mb` (default 256 MB). TF history is pruned behind the emitted frames. A file without a
readable summary (truncated, still being recorded) or without chunk indexes is read linearly in file order
(the library's own fallback would sort the whole file in memory).

unit_report(unit) (and describe()["units"][<file>], for the units read in this process) holds per-unit
statistics: cameras and topics, images seen/used/unpaired/late, dropped frames, ignored topics, notes. The
manifest's source.units lists them for every unit, from the part records.

One unit per MCAP file; scene = file stem (or `scene=` for a single file). Options:
  vehicle_frame="base_link", world_frame=None (auto), camera_map=None, calibration_topics=None,
  static_tf_topics=None, camera_axes="opencv", sync_tolerance_ms=50, tf_tolerance_ms=50,
  lookahead_s=1.0, tf_wait_s=2.0, max_pending_mb=256, scene=None, cameras=None (camera names to keep),
  scenes=None (file stems to keep), tolerance_ms (alias of sync_tolerance_ms, the CLI's --tolerance-ms).
"""

from __future__ import annotations

import base64
import contextlib
import functools
import io
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import check_encoded, sniff_format
from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.data.sources.mcap_read import iter_indexed
from tritool.data.sources.tf_tree import TfLookupError, TfTree, transform_from_xyzw
from tritool.errors import TritoolError
from tritool.geometry.camera import T_WAYMOCAM_CVCAM

MCAP_MAGIC = b"\x89MCAP0\r\n"

IMAGE_SCHEMAS = {
    "foxglove.CompressedImage": ("foxglove", "compressed"),
    "foxglove.RawImage": ("foxglove", "raw"),
    "sensor_msgs/msg/CompressedImage": ("ros2", "compressed"),
    "sensor_msgs/msg/Image": ("ros2", "raw"),
}
CALIB_SCHEMAS = {"foxglove.CameraCalibration": "foxglove", "sensor_msgs/msg/CameraInfo": "ros2"}
TF_SCHEMAS = {"foxglove.FrameTransform": "foxglove", "foxglove.FrameTransforms": "foxglove",
              "tf2_msgs/msg/TFMessage": "ros2"}
ROS1_NAMES = {"sensor_msgs/CompressedImage", "sensor_msgs/Image", "sensor_msgs/CameraInfo", "tf2_msgs/TFMessage",
              "tf/tfMessage"}
WORLD_CANDIDATES = ("map", "world", "odom")
_IMAGE_SUFFIX_PARTS = {"compressed", "raw", "rect", "image"}


# ------------------------------------------------------------------------------------------ options


def _as_map(value, what: str) -> dict[str, str] | None:
    """dict, JSON object text, or 'a=b,c=d' -> dict (CLI options arrive as text)."""
    if value is None or value == "" or value == {}:
        return None
    if isinstance(value, dict):
        return {str(k): str(v) for k, v in value.items()}
    text = str(value).strip()
    if text.startswith("{"):
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise TritoolError(f"{what}: not a JSON object ({e})") from None
        return {str(k): str(v) for k, v in d.items()}
    out = {}
    for part in text.split(","):
        if "=" not in part:
            raise TritoolError(f"{what}: expected topic=name pairs separated by commas, got {part!r}")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _as_list(value) -> list[str]:
    if not value:
        return []
    if isinstance(value, str):
        return [s.strip() for s in value.split(",") if s.strip()]
    return [str(v) for v in value]


def _as_float(value, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TritoolError(f"{what} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v < 0:
        raise TritoolError(f"{what} must be a finite number >= 0, got {value!r}")
    return v


# ------------------------------------------------------------------------------- message accessors


def _json_message(data) -> dict:
    return json.loads(bytes(data))  # message data is a memoryview into its chunk (mcap_read)


def _get(obj, name: str, default=None):
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _has(obj, name: str) -> bool:
    if isinstance(obj, dict):
        return obj.get(name) is not None
    if hasattr(obj, "HasField"):  # protobuf message field: presence, not default value
        try:
            return obj.HasField(name)
        except ValueError:
            return True
    return getattr(obj, name, None) is not None


# (seconds, nanoseconds) field names: Foxglove protobuf Timestamp, ROS 2 Time, Foxglove JSON
_STAMP_FIELDS = (("seconds", "nanos"), ("sec", "nanosec"), ("sec", "nsec"))


def _stamp_ns(t) -> int:
    """Foxglove protobuf Timestamp (seconds, nanos), Foxglove JSON {sec, nsec}, ROS 2 Time (sec, nanosec)."""
    if t is None:
        return 0
    # The first pair present in full; a failed getattr on a protobuf message costs ~1 us, and each image
    # and transform has a stamp.
    for sec_name, nsec_name in _STAMP_FIELDS:
        sec = _get(t, sec_name, None)
        if sec is not None:
            nsec = _get(t, nsec_name, None)
            if nsec is not None:
                return int(sec) * 1_000_000_000 + int(nsec)
    sec = _get(t, "sec", None)
    if sec is None:
        sec = _get(t, "seconds", 0)
    nsec = _get(t, "nsec", None)
    if nsec is None:
        nsec = _get(t, "nanosec", None)
    if nsec is None:
        nsec = _get(t, "nanos", 0)
    return int(sec) * 1_000_000_000 + int(nsec)


def _bytes(v, json_encoded: bool) -> bytes:
    if v is None:
        return b""
    if json_encoded and isinstance(v, str):
        return base64.b64decode(v, validate=True)
    if isinstance(v, list):  # JSON arrays of byte values
        return bytes(v)
    return bytes(v)


@dataclass
class _Img:
    stamp_ns: int
    frame_id: str
    data: bytes
    kind: str  # "compressed" | "raw"
    fmt: str = ""
    width: int = 0
    height: int = 0
    encoding: str = ""
    step: int = 0
    bigendian: bool = False


@dataclass
class _Cal:
    stamp_ns: int
    frame_id: str
    width: int
    height: int
    K: np.ndarray
    model: str
    D: np.ndarray


def _image(obj, family: str, kind: str, json_encoded: bool) -> _Img:
    if family == "ros2":
        header = _get(obj, "header")
        stamp, frame_id = _stamp_ns(_get(header, "stamp")), str(_get(header, "frame_id", "") or "")
    else:
        stamp, frame_id = _stamp_ns(_get(obj, "timestamp")), str(_get(obj, "frame_id", "") or "")
    data = _bytes(_get(obj, "data"), json_encoded)
    if kind == "compressed":
        return _Img(stamp, frame_id, data, kind, fmt=str(_get(obj, "format", "") or ""))
    return _Img(stamp, frame_id, data, kind, width=int(_get(obj, "width", 0) or 0),
                height=int(_get(obj, "height", 0) or 0), encoding=str(_get(obj, "encoding", "") or ""),
                step=int(_get(obj, "step", 0) or 0), bigendian=bool(_get(obj, "is_bigendian", 0) or 0))


def _calibration_key(obj, family: str) -> tuple:
    """What `_calibration` reads from a message, less its stamp (which it does not use): cameras publish
    the same calibration with every image, so equal keys can share one validated `_Cal`."""
    if family == "ros2":
        fid, K, D = _get(_get(obj, "header"), "frame_id"), _get(obj, "k"), _get(obj, "d")
    else:
        fid, K, D = _get(obj, "frame_id"), _get(obj, "K"), _get(obj, "D")
    return (fid, _get(obj, "width"), _get(obj, "height"), _get(obj, "distortion_model"),
            tuple(K or ()), tuple(D or ()))


def _calibration(obj, family: str) -> _Cal:
    if family == "ros2":
        header = _get(obj, "header")
        stamp, frame_id = _stamp_ns(_get(header, "stamp")), str(_get(header, "frame_id", "") or "")
        K, D = _get(obj, "k"), _get(obj, "d")
    else:
        stamp, frame_id = _stamp_ns(_get(obj, "timestamp")), str(_get(obj, "frame_id", "") or "")
        K, D = _get(obj, "K"), _get(obj, "D")
    K = np.asarray(list(K or []), dtype=np.float64)
    if K.shape != (9,):
        raise ValueError(f"K has {K.size} values, expected 9 (row-major 3x3)")
    K = K.reshape(3, 3)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K is not a valid camera matrix: {K.reshape(-1).tolist()}")
    model, dist = _distortion(str(_get(obj, "distortion_model", "") or ""), list(D or []))
    return _Cal(stamp, frame_id, int(_get(obj, "width", 0) or 0), int(_get(obj, "height", 0) or 0), K, model, dist)


def _distortion(model: str, D: list) -> tuple[str, np.ndarray]:
    """ROS/Foxglove distortion model names -> tritool's (none, plumb_bob, equidistant)."""
    d = np.asarray(D, dtype=np.float64).reshape(-1)
    m = model.strip().lower()
    if m in ("", "none") and not np.any(d):
        return "none", np.zeros(0)
    if m in ("", "plumb_bob", "radtan", "radial_tangential", "brown_conrady", "opencv"):
        if d.size > 5 and not np.any(d[5:]):
            d = d[:5]
        return ("plumb_bob", np.pad(d, (0, 5 - d.size))) if d.size <= 5 else ("rational_polynomial", d)
    if m == "rational_polynomial":
        if not np.any(d[5:]):
            return "plumb_bob", np.pad(d[:5], (0, max(0, 5 - d[:5].size)))
        return "rational_polynomial", d  # kept: the ingest validator names it as unsupported
    if m in ("equidistant", "fisheye", "kannala_brandt"):
        return "equidistant", d
    return m, d


def _transforms(obj, schema_name: str, family: str) -> list[tuple[str, str, int, np.ndarray]]:
    """(parent, child, stamp_ns, T_parent_child) for each transform in a TF message."""
    out = []
    if schema_name == "foxglove.FrameTransform":
        items = [obj]
    else:
        items = list(_get(obj, "transforms", None) or [])
    for tr in items:
        if family == "ros2":
            header = _get(tr, "header")
            parent, stamp = str(_get(header, "frame_id", "") or ""), _stamp_ns(_get(header, "stamp"))
            child = str(_get(tr, "child_frame_id", "") or "")
            body = _get(tr, "transform")
            t, q = _get(body, "translation"), _get(body, "rotation")
            has_q = q is not None
        else:
            parent, child = str(_get(tr, "parent_frame_id", "") or ""), str(_get(tr, "child_frame_id", "") or "")
            stamp = _stamp_ns(_get(tr, "timestamp"))
            t, q, has_q = _get(tr, "translation"), _get(tr, "rotation"), _has(tr, "rotation")
        xyz = [float(_get(t, k, 0.0) or 0.0) for k in "xyz"] if t is not None else [0.0, 0.0, 0.0]
        # Quaternion fields read by name, x, y, z, w (ROS/Foxglove order); an absent rotation is identity.
        xyzw = [float(_get(q, k, 0.0) or 0.0) for k in "xyzw"] if has_q else [0.0, 0.0, 0.0, 1.0]
        n = math.sqrt(sum(v * v for v in xyzw))
        if not (all(math.isfinite(v) for v in xyz) and math.isfinite(n)) or abs(n - 1.0) > 1e-3:
            raise ValueError(f"transform {parent!r} <- {child!r}: rotation (x,y,z,w)={xyzw} is not a unit quaternion"
                             f" or translation {xyz} is not finite")
        if not parent or not child:
            raise ValueError(f"transform without frame ids (parent={parent!r}, child={child!r})")
        out.append((parent, child, stamp, transform_from_xyzw(xyz, xyzw)))
    return out


# ------------------------------------------------------------------------------------ raw pixels

_RAW_LAYOUT = {  # encoding -> (channels, bytes per channel)
    "rgb8": (3, 1), "bgr8": (3, 1), "8uc3": (3, 1), "rgba8": (4, 1), "bgra8": (4, 1), "8uc4": (4, 1),
    "mono8": (1, 1), "8uc1": (1, 1), "mono16": (1, 2), "16uc1": (1, 2), "rgb16": (3, 2), "bgr16": (3, 2),
    "bayer_rggb8": (1, 1), "bayer_bggr8": (1, 1), "bayer_gbrg8": (1, 1), "bayer_grbg8": (1, 1),
    "uyvy": (2, 1), "yuv422": (2, 1), "yuyv": (2, 1), "yuv422_yuy2": (2, 1),
}


def raw_to_rgb8(data: bytes, width: int, height: int, encoding: str, step: int = 0, bigendian: bool = False) -> bytes:
    """Raw pixel buffer (ROS / Foxglove encodings, rows `step` bytes apart) -> H*W*3 uint8 RGB bytes."""
    import cv2

    enc = encoding.strip().lower()
    if enc not in _RAW_LAYOUT:
        raise ValueError(f"raw image encoding {encoding!r} not supported (supported: {sorted(_RAW_LAYOUT)})")
    if width <= 0 or height <= 0:
        raise ValueError(f"raw image has size {width}x{height}")
    ch, nbytes = _RAW_LAYOUT[enc]
    row = width * ch * nbytes
    step = step or row
    if step < row or len(data) < step * (height - 1) + row:
        raise ValueError(f"raw {encoding} image {width}x{height} (step {step}) needs {step * height} bytes, has {len(data)}")
    buf = np.frombuffer(data, dtype=np.uint8)
    if len(buf) < step * height:  # last row may lack padding
        buf = np.concatenate([buf, np.zeros(step * height - len(buf), np.uint8)])
    rows = buf[: step * height].reshape(height, step)[:, :row]
    if nbytes == 2:
        a16 = np.ascontiguousarray(rows).view(">u2" if bigendian else "<u2").reshape(height, width, ch)
        a = (a16 >> 8).astype(np.uint8)
    else:
        a = np.ascontiguousarray(rows).reshape(height, width, ch)
    if enc in ("rgb8", "rgb16"):
        rgb = a
    elif enc in ("bgr8", "8uc3", "bgr16"):
        rgb = a[..., ::-1]
    elif enc == "rgba8":
        rgb = a[..., :3]
    elif enc in ("bgra8", "8uc4"):
        rgb = a[..., 2::-1]
    elif enc in ("mono8", "8uc1", "mono16", "16uc1"):
        rgb = np.repeat(a, 3, axis=2)
    elif enc.startswith("bayer_"):
        # ROS pattern names the top-left 2x2; OpenCV names the pattern from the second row/column
        # (as cv_bridge maps them): rggb -> BayerBG, bggr -> BayerRG, gbrg -> BayerGR, grbg -> BayerGB.
        code = {"bayer_rggb8": cv2.COLOR_BayerBG2RGB, "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
                "bayer_gbrg8": cv2.COLOR_BayerGR2RGB, "bayer_grbg8": cv2.COLOR_BayerGB2RGB}[enc]
        rgb = cv2.cvtColor(a[..., 0], code)
    elif enc in ("uyvy", "yuv422"):
        rgb = cv2.cvtColor(a, cv2.COLOR_YUV2RGB_UYVY)
    else:  # yuyv, yuv422_yuy2
        rgb = cv2.cvtColor(a, cv2.COLOR_YUV2RGB_YUYV)
    return np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()


def _compressed_format(declared: str, data: bytes) -> str:
    sniffed = sniff_format(data)
    if sniffed:
        return sniffed
    d = declared.lower()
    if "jpeg" in d or "jpg" in d:
        return "jpeg"
    if "png" in d:
        return "png"
    return d or "unknown"


# --------------------------------------------------------------------------------- topic naming


def _parts(topic: str) -> list[str]:
    return [p for p in topic.split("/") if p]


def _image_namespace(topic: str) -> list[str]:
    parts = _parts(topic)
    while len(parts) > 1 and (parts[-1].startswith("image") or parts[-1] in _IMAGE_SUFFIX_PARTS):
        parts = parts[:-1]
    return parts


def _calib_namespace(topic: str) -> list[str]:
    parts = _parts(topic)
    if len(parts) > 1:
        parts = parts[:-1]  # camera_info, calibration, camera_calibration, ...
    return parts


def _is_depth_topic(topic: str) -> bool:
    return any("depth" in p.lower() for p in _parts(topic))


def camera_names_for(topics: list[str]) -> dict[str, str]:
    """Image topic -> camera name: the topic without trailing image*/compressed parts, made unique."""
    return dict(_camera_names_for(tuple(topics)))


@functools.lru_cache(maxsize=256)  # every file of a recording has the same topics
def _camera_names_for(topics: tuple[str, ...]) -> dict[str, str]:
    names = {t: (_image_namespace(t) or [t])[-1] for t in topics}
    counts = Counter(names.values())
    for t in topics:
        if counts[names[t]] > 1:
            names[t] = "_".join(_image_namespace(t)) or t
    counts = Counter(names.values())
    for t in topics:
        if counts[names[t]] > 1:
            names[t] = "_".join(_parts(t)) or t
    return names


def pair_calibrations(image_topics: list[str], calib_topics: list[str]) -> dict[str, str]:
    """Image topic -> calibration topic by the longest shared topic prefix (unique best only)."""
    return dict(_pair_calibrations(tuple(image_topics), tuple(calib_topics)))


@functools.lru_cache(maxsize=256)
def _pair_calibrations(image_topics: tuple[str, ...], calib_topics: tuple[str, ...]) -> dict[str, str]:
    out = {}
    for it in image_topics:
        ns = _image_namespace(it)
        scored = []
        for ct in calib_topics:
            cns = _calib_namespace(ct)
            n = 0
            while n < min(len(ns), len(cns)) and ns[n] == cns[n]:
                n += 1
            if n > 0:
                scored.append((n, ct))
        if scored:
            best = max(s for s, _ in scored)
            top = [ct for s, ct in scored if s == best]
            if len(top) == 1:
                out[it] = top[0]
    return out


# ------------------------------------------------------------------------------------- the source


class McapSource(Source):
    format = "mcap"

    def __init__(self, path: Path, vehicle_frame: str = "base_link", world_frame: str | None = None,
                 camera_map: dict[str, str] | str | None = None, calibration_topics: dict[str, str] | str | None = None,
                 static_tf_topics: list[str] | str | None = None, camera_axes: str = "opencv",
                 sync_tolerance_ms: float = 50.0, tf_tolerance_ms: float = 50.0, lookahead_s: float = 1.0,
                 tf_wait_s: float = 2.0, max_pending_mb: float = 256.0, scene: str | None = None,
                 cameras: list[str] | str | None = None, scenes: list[str] | str | None = None,
                 tolerance_ms: float | None = None, **_):
        super().__init__(path)
        if tolerance_ms is not None:  # the CLI's --tolerance-ms
            sync_tolerance_ms = tolerance_ms
        self.camera_filter = _as_list(cameras) or None
        self.scene_filter = _as_list(scenes) or None
        self.vehicle_frame = str(vehicle_frame)
        self.world_frame = str(world_frame) if world_frame else None
        self.camera_map = _as_map(camera_map, "camera_map")
        self.calibration_topics = _as_map(calibration_topics, "calibration_topics") or {}
        self.static_tf_topics = _as_list(static_tf_topics)
        if camera_axes not in ("opencv", "flu"):
            raise TritoolError(f"camera_axes must be 'opencv' or 'flu', got {camera_axes!r}")
        self.camera_axes = camera_axes
        self.sync_tolerance_ns = int(_as_float(sync_tolerance_ms, "sync_tolerance_ms") * 1e6)
        self.tf_tolerance_ns = int(_as_float(tf_tolerance_ms, "tf_tolerance_ms") * 1e6)
        self.lookahead_ns = int(_as_float(lookahead_s, "lookahead_s") * 1e9)
        self.tf_wait_ns = int(_as_float(tf_wait_s, "tf_wait_s") * 1e9)
        self.max_pending_bytes = int(_as_float(max_pending_mb, "max_pending_mb") * 2**20)
        self.scene = scene
        self._stats: dict[str, dict] = {}  # per unit, filled by frames() in this process

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        if path.is_file():
            if path.suffix == ".mcap":
                return True
            try:
                with open(path, "rb") as f:
                    return f.read(8) == MCAP_MAGIC
            except OSError:
                return False
        # cheap: this folder and its children only (units() searches the whole tree)
        return path.is_dir() and (any(path.glob("*.mcap")) or any(path.glob("*/*.mcap")))

    def _files(self) -> list[Path]:
        if self.path.is_file():
            return [self.path]
        return sorted(p for p in self.path.rglob("*.mcap") if p.is_file())

    def units(self) -> list[Unit]:
        # Import the readers and decoders here, in the process that lists the units: --workers processes
        # forked from it then start with them loaded instead of importing them each.
        try:
            import mcap.reader  # noqa: F401
            import mcap_protobuf.decoder  # noqa: F401
            import mcap_ros2.decoder  # noqa: F401
        except ImportError:  # reported where a file needs them
            pass

        files = self._files()
        if self.scene and len(files) > 1:
            raise TritoolError(f"scene={self.scene!r} names one scene but the folder has {len(files)} MCAP files",
                               self.path)
        stems = Counter(f.stem for f in files)
        out = []
        for f in files:
            rel = f.name if self.path.is_file() else str(f.relative_to(self.path))
            if self.scene:
                scene = self.scene
            elif stems[f.stem] == 1:
                scene = f.stem
            else:
                scene = str(Path(rel).with_suffix("")).replace("/", "_")
            out.append(Unit(id=rel, scenes=(scene,), files=(str(f),)))
        if self.scene_filter:
            names = [u.scenes[0] for u in out]
            unknown = sorted(set(self.scene_filter) - set(names))
            if unknown:
                raise TritoolError(f"unknown scene(s) {unknown}; this source has {names}", self.path)
            out = [u for u in out if u.scenes[0] in self.scene_filter]
        return out

    def describe(self) -> dict:
        d = {
            "format": self.format,
            "path": str(self.path),
            "vehicle_frame": self.vehicle_frame,
            "world_frame": self.world_frame or f"auto (first of {list(WORLD_CANDIDATES)} connected)",
            "camera_frames": ("OpenCV optical frames (x right, y down, z forward; ROS *_optical_frame)"
                              if self.camera_axes == "opencv" else "x forward, y left, z up (converted)"),
            "sync_tolerance_ms": self.sync_tolerance_ns / 1e6,
            "tf_tolerance_ms": self.tf_tolerance_ns / 1e6,
        }
        if self.camera_map:
            d["camera_map"] = self.camera_map
        if self.camera_filter:
            d["cameras"] = self.camera_filter
        if self._stats:
            d["units"] = self._stats
        return d

    def unit_report(self, unit: Unit) -> dict | None:
        return self._stats.get(unit.id)

    def frames(self, unit: Unit) -> Iterator[Frame | BadRecord]:
        reader = _UnitReader(self, unit)
        try:
            yield from reader.run()
        finally:
            self._stats[unit.id] = reader.stats()


# ------------------------------------------------------------------------------------ per-unit pass

_DECODERS: dict[tuple, Any] = {}  # (message encoding, schema name, schema encoding, schema data) -> decoder


@dataclass
class _Channel:
    topic: str
    schema_name: str
    kind: str | None  # image | calib | tf | None (ignored)
    family: str = ""
    subkind: str = ""  # compressed | raw for images
    json: bool = False
    decoder: Any = None
    problem: str | None = None  # why a known-kind channel cannot be read
    static: bool = False


@dataclass
class _Camera:
    name: str
    topic: str
    calib_topic: str | None = None
    frame_id: str = ""
    images: int = 0
    used: int = 0
    unpaired: int = 0
    late: int = 0


@dataclass
class _Group:
    anchor: int
    images: dict[str, _Img] = field(default_factory=dict)
    nbytes: int = 0

    @property
    def last(self) -> int:
        return max(i.stamp_ns for i in self.images.values())


class _UnitReader:
    def __init__(self, src: McapSource, unit: Unit):
        self.src = src
        self.unit = unit
        self.path = Path(unit.files[0])
        self.scene = unit.scenes[0] if unit.scenes else self.path.stem
        self.tf = TfTree(tolerance_ns=src.tf_tolerance_ns)
        self.channels: dict[int, _Channel] = {}
        self.cameras: dict[str, _Camera] = {}  # by image topic
        self.calibs: dict[str, _Cal] = {}  # calibration topic -> latest valid message
        self._calib_by_key: dict[str, tuple[tuple, _Cal]] = {}  # topic -> (_calibration_key, its _Cal)
        self._extra: dict[tuple[str, str], str] = {}  # (topic, frame_id) -> CameraImage.extra_json
        self.calib_topics: set[str] = set()
        self.rig: list[str] | None = None  # image topics of the cameras in this unit's frames
        self.excluded: set[str] = set()
        self.world: str | None = None
        self.pending: list[_Group] = []
        self.pending_bytes = 0
        self.watermark: int | None = None
        self.last_frame_ts: int | None = None
        self.n_frames = 0
        self.n_messages = 0
        self.counts: dict[int, int] | None = None
        self.ignored: dict[str, str] = {}
        self.notes: list[str] = []
        self.dropped_groups = 0
        self.bad_frames = 0
        self.stamp_fallbacks = 0
        self.max_pending_images = 0
        self._factories = None

    # ----------------------------------------------------------------------------------- stats
    def stats(self) -> dict:
        return {
            "scene": self.scene,
            "frames": self.n_frames,
            "messages_read": self.n_messages,
            "world_frame": self.world,
            "cameras": {
                c.name: {"topic": c.topic, "calibration_topic": c.calib_topic, "frame_id": c.frame_id,
                         "images": c.images, "used": c.used, "unpaired": c.unpaired, "late": c.late,
                         "in_rig": self.rig is not None and c.topic in self.rig}
                for c in self.cameras.values()
            },
            "incomplete_frames_dropped": self.dropped_groups,
            "frames_with_bad_transforms": self.bad_frames,
            "stamps_from_log_time": self.stamp_fallbacks,
            "max_pending_images": self.max_pending_images,
            "ignored_topics": dict(sorted(self.ignored.items())),
            "notes": self.notes,
        }

    # ------------------------------------------------------------------------------------ main
    def run(self) -> Iterator[Frame | BadRecord]:
        from mcap.reader import NonSeekingReader, make_reader

        try:
            f = open(self.path, "rb")
        except OSError as e:
            yield BadRecord(str(self.path), f"cannot open ({e.strerror or e})")
            return
        with f:
            try:
                reader = make_reader(f, validate_crcs=True)
            except Exception as e:  # bad magic, empty file
                yield BadRecord(str(self.path), f"not an MCAP file ({type(e).__name__}: {e})")
                return
            summary = None
            try:
                summary = reader.get_summary()
            except Exception as e:  # no footer: truncated or still being written
                self.notes.append(f"no readable summary ({type(e).__name__}); read linearly")
            if summary is not None and summary.chunk_indexes:
                if summary.statistics is not None:
                    self.counts = dict(summary.statistics.channel_message_counts)
                for ch in sorted(summary.channels.values(), key=lambda c: c.id):
                    sch = summary.schemas.get(ch.schema_id) if ch.schema_id else None
                    yield from self._register(ch, sch)
                wanted = sorted({c.topic for c in self.channels.values() if c.kind and not c.problem})
                if not wanted:
                    yield from self._finish(corrupt=False)
                    return
                messages = iter_indexed(f, summary, topics=wanted, validate_crcs=True)
            else:
                f.seek(0)
                # Linear pass in file order (no index, so no log-time merge): never loads the whole file.
                messages = NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False)
            it = iter(messages)
            while True:
                try:
                    schema, channel, message = next(it)
                except StopIteration:
                    break
                except Exception as e:  # corrupt chunk, CRC mismatch, truncated record, bad compression
                    yield from self._drain(force=True)
                    yield BadRecord(
                        str(self.path),
                        f"MCAP truncated or corrupt after {self.n_messages} messages "
                        f"({type(e).__name__}: {str(e)[:200]}); later data not read",
                    )
                    yield from self._finish(corrupt=True)
                    return
                self.n_messages += 1
                yield from self._message(schema, channel, message)
                if self.rig is not None and not self.rig:
                    break  # every camera was left out (reported): nothing more to read
            yield from self._drain(force=True)
            yield from self._finish(corrupt=False)

    def _finish(self, corrupt: bool) -> Iterator[BadRecord]:
        if self.rig is None:
            yield from self._decide_rig()
        if corrupt or self.n_frames:
            return
        if not self.cameras:
            found = {c.topic: c.schema_name for c in self.channels.values()}
            yield BadRecord(str(self.path), f"no camera image topics found (topics: {found or 'none'})")
        elif self.rig:
            per_cam = {c.name: f"{c.images} images" for c in self.cameras.values() if c.topic in self.rig}
            yield BadRecord(
                str(self.path),
                f"no complete multi-camera frame ({per_cam}; sync_tolerance_ms="
                f"{self.src.sync_tolerance_ns / 1e6:g}); check the cameras' timestamps or camera_map",
            )

    # ------------------------------------------------------------------------------- channels
    def _decoder_for(self, channel, schema):
        # Decoders are pure functions of the schema, so one built for an earlier file (same message
        # encoding, schema name, encoding and text) is reused: building one (protobuf descriptor pools,
        # generated classes; ROS 2 msg parsing) costs more than reading a short log's messages.
        key = (channel.message_encoding, schema.name, schema.encoding, bytes(schema.data)) if schema else None
        if key is not None and key in _DECODERS:
            return _DECODERS[key]
        dec = self._new_decoder(channel, schema)
        if key is not None:
            if len(_DECODERS) >= 256:
                _DECODERS.clear()
            _DECODERS[key] = dec
        return dec

    def _new_decoder(self, channel, schema):
        if self._factories is None:
            from mcap_protobuf.decoder import DecoderFactory as PbFactory
            from mcap_ros2.decoder import DecoderFactory as Ros2Factory

            self._factories = (PbFactory(), Ros2Factory())
        pb, ros2 = self._factories
        dec = pb.decoder_for(channel.message_encoding, schema)  # protobuf parses a memoryview as it is
        if dec is not None:
            return dec
        with contextlib.redirect_stderr(io.StringIO()):  # the ROS 2 msg parser prints its errors
            dec = ros2.decoder_for(channel.message_encoding, schema)
        if dec is None:
            return None
        # The CDR reader wants bytes; message data is a memoryview into its chunk (mcap_read).
        return lambda data: dec(bytes(data))

    def _register(self, channel, schema) -> Iterator[BadRecord]:
        name = schema.name if schema is not None else ""
        enc = channel.message_encoding
        info = _Channel(channel.topic, name, None)
        if name in IMAGE_SCHEMAS:
            info.kind = "image"
            info.family, info.subkind = IMAGE_SCHEMAS[name]
        elif name in CALIB_SCHEMAS:
            info.kind, info.family = "calib", CALIB_SCHEMAS[name]
        elif name in TF_SCHEMAS:
            info.kind, info.family = "tf", TF_SCHEMAS[name]
        elif name in ROS1_NAMES:
            info.kind = "image" if "Image" in name else ("calib" if "CameraInfo" in name else "tf")
            info.problem = f"ROS 1 messages ({name}, encoding {enc}) are not supported; convert the log to ROS 2"
        mapped = self.src.camera_map is not None and channel.topic in self.src.camera_map
        where = f"{self.path} topic {channel.topic}"
        self.channels[channel.id] = info
        if mapped and info.kind in ("calib", "tf"):
            yield BadRecord(where, f"camera_map names topic {channel.topic!r} but its schema {name!r} is not an "
                                   f"image schema we read ({sorted(IMAGE_SCHEMAS)})")
        elif mapped and info.kind is None:
            info.kind = "image"
            info.problem = (f"camera_map names topic {channel.topic!r} but its schema {name or '(none)'!r} "
                            f"(encoding {enc}) is not an image schema we read ({sorted(IMAGE_SCHEMAS)})")
        # Image topics that are not cameras of this unit: ignored quietly (listed in describe()).
        skip = None
        if info.kind is None:
            skip = name or f"(no schema, {enc})"
        elif info.kind == "image" and not mapped:
            if self.src.camera_map is not None:
                skip = f"{name} (not in camera_map)"
            elif _is_depth_topic(channel.topic):  # image_transport compressedDepth, depth cameras
                skip = f"{name} (depth image; name it in camera_map to read it anyway)"
            elif self.counts is not None and self.counts.get(channel.id, 1) == 0:
                skip = f"{name} (no messages)"
        if skip is not None:
            info.kind = None
            self.ignored[channel.topic] = skip
            return
        if not info.problem:
            if enc == "json" and info.family == "foxglove":
                info.json = True
                info.decoder = _json_message
            elif (info.family == "foxglove" and enc == "protobuf") or (info.family == "ros2" and enc == "cdr"):
                try:
                    info.decoder = self._decoder_for(channel, schema)
                except Exception as e:
                    info.problem = f"cannot build a decoder from its schema ({type(e).__name__}: {e})"
                if info.decoder is None and info.problem is None:
                    info.problem = f"schema encoding {schema.encoding!r} with message encoding {enc!r} not supported"
            else:
                info.problem = f"message encoding {enc!r} not supported for {name} (need protobuf, json or cdr)"
        if info.kind == "tf":
            info.static = channel.topic in self.src.static_tf_topics or channel.topic.rstrip("/").endswith("tf_static")
        if info.kind == "image" and channel.topic not in self.cameras:
            self._add_camera(channel.topic)
        elif info.kind == "calib" and not info.problem:
            self.calib_topics.add(channel.topic)
            self._pair_calibrations()
        if info.problem:
            if info.kind == "image":
                self.excluded.add(channel.topic)
                yield BadRecord(where, f"camera {self.cameras[channel.topic].name}: {info.problem}; camera left out")
            else:
                yield BadRecord(where, info.problem)

    def _add_camera(self, topic: str):
        self.cameras[topic] = _Camera(name="", topic=topic)
        names = camera_names_for(list(self.cameras))
        for t, cam in self.cameras.items():
            cam.name = (self.src.camera_map or {}).get(t) or names[t]
        self._pair_calibrations()

    def _pair_calibrations(self):
        auto = pair_calibrations(list(self.cameras), sorted(self.calib_topics))
        for t, cam in self.cameras.items():
            cam.calib_topic = self.src.calibration_topics.get(t) or auto.get(t) or cam.calib_topic

    # ------------------------------------------------------------------------------- messages
    def _message(self, schema, channel, message) -> Iterator[Frame | BadRecord]:
        info = self.channels.get(channel.id)
        if info is None:
            yield from self._register(channel, schema)
            info = self.channels[channel.id]
        if not info.kind or info.problem:
            return
        if info.kind == "image" and (channel.topic in self.excluded or
                                     (self.rig is not None and channel.topic not in self.rig)):
            return  # a camera left out of this unit: not even decoded
        where = f"{self.path} topic {channel.topic} log_time {message.log_time}"
        try:
            obj = info.decoder(message.data)
            if info.kind == "image":
                img = _image(obj, info.family, info.subkind, info.json)
            elif info.kind == "calib":
                key = _calibration_key(obj, info.family)
                seen = self._calib_by_key.get(channel.topic)
                cal = seen[1] if seen is not None and seen[0] == key else _calibration(obj, info.family)
                self._calib_by_key[channel.topic] = (key, cal)
            else:
                tfs = _transforms(obj, info.schema_name, info.family)
        except Exception as e:  # DecodeError, CDR underflow, bad base64, missing fields, bad values
            yield BadRecord(where, f"bad {info.schema_name} message ({type(e).__name__}: {str(e)[:200]})")
            return
        if info.kind == "calib":
            self.calibs[channel.topic] = cal
            return
        if info.kind == "tf":
            for parent, child, stamp, T in tfs:
                try:
                    self.tf.add(parent, child, T, stamp or message.log_time, static=info.static)
                except ValueError as e:
                    yield BadRecord(where, str(e))
            yield from self._drain(force=False)
            return
        if not img.data:
            yield BadRecord(where, f"{info.schema_name} has no image data")
            return
        if img.stamp_ns == 0:
            img.stamp_ns = int(message.log_time)
            self.stamp_fallbacks += 1
        cam = self.cameras[channel.topic]
        cam.images += 1
        cam.frame_id = img.frame_id or cam.frame_id
        self._add_image(channel.topic, img)
        yield from self._drain(force=False)

    def _add_image(self, topic: str, img: _Img):
        s = img.stamp_ns
        cam = self.cameras[topic]
        if self.last_frame_ts is not None and s <= self.last_frame_ts:
            cam.late += 1  # its frame was already written (arrived later than lookahead_s)
            return
        self.watermark = s if self.watermark is None else max(self.watermark, s)
        best = None
        for g in self.pending:
            d = abs(s - g.anchor)
            if topic not in g.images and d <= self.src.sync_tolerance_ns and (best is None or d < best[0]):
                best = (d, g)
        if best is None:
            g = _Group(anchor=s)
            i = 0
            while i < len(self.pending) and self.pending[i].anchor <= s:
                i += 1
            self.pending.insert(i, g)
        else:
            g = best[1]
        g.images[topic] = img
        g.nbytes += len(img.data)
        self.pending_bytes += len(img.data)
        self.max_pending_images = max(self.max_pending_images, sum(len(p.images) for p in self.pending))

    # ------------------------------------------------------------------------------- emitting
    def _wanted(self, topic: str) -> bool:
        f = self.src.camera_filter
        return topic not in self.excluded and (not f or self.cameras[topic].name in f)

    def _needed_chains(self) -> list[tuple[str, str]]:
        topics = self.rig if self.rig is not None else [t for t in self.cameras if self._wanted(t)]
        v = self.src.vehicle_frame
        chains = [(v, self._frame_id(t)) for t in topics if self._frame_id(t)]
        world = self.world if self.rig is not None else (self.src.world_frame or self._auto_world())
        if world:
            chains.append((world, v))
        return chains

    def _frame_id(self, topic: str) -> str:
        cam = self.cameras[topic]
        if cam.frame_id:
            return cam.frame_id
        cal = self._calib(topic)
        return cal.frame_id if cal is not None else ""

    def _calib(self, topic: str) -> _Cal | None:
        cam = self.cameras[topic]
        if cam.calib_topic:
            return self.calibs.get(cam.calib_topic)
        if cam.frame_id:  # pair by frame id when no topic shares a prefix
            hits = [(t, c) for t, c in self.calibs.items() if c.frame_id == cam.frame_id]
            if len(hits) == 1:
                cam.calib_topic = hits[0][0]
                return hits[0][1]
        return None

    def _auto_world(self) -> str | None:
        for w in WORLD_CANDIDATES:
            if self.tf.has_frame(w) and self.tf.connected(w, self.src.vehicle_frame):
                return w
        return None

    def _ready(self, g: _Group) -> bool:
        if self.watermark is None or self.watermark - g.anchor <= self.src.sync_tolerance_ns + self.src.lookahead_ns:
            return False
        if self.watermark - g.anchor > self.src.tf_wait_ns:
            return True
        last = g.last
        for target, source in self._needed_chains():
            if not self.tf.connected(target, source) or not self.tf.covers(target, source, last):
                return False
        return True

    def _drain(self, force: bool) -> Iterator[Frame | BadRecord]:
        while self.pending:
            g = self.pending[0]
            if not (force or self.pending_bytes > self.src.max_pending_bytes or self._ready(g)):
                return
            self.pending.pop(0)
            self.pending_bytes -= g.nbytes
            self.tf.prune(g.anchor - self.src.sync_tolerance_ns - self.src.tf_tolerance_ns - 1_000_000_000)
            if self.rig is None:
                yield from self._decide_rig()
            yield from self._emit(g)
            if self.rig is not None and not self.rig:
                self.pending.clear()
                self.pending_bytes = 0
                return

    def _decide_rig(self) -> Iterator[BadRecord]:
        """Fix the unit's cameras once, at the first frame: drop (and report) the unusable ones."""
        v = self.src.vehicle_frame
        rig = []
        if self.src.camera_map is not None:
            seen = {c.topic for c in self.channels.values()}
            for t in self.src.camera_map:
                if t not in seen:
                    yield BadRecord(f"{self.path} topic {t}",
                                    f"camera_map names topic {t!r}, which this file does not have "
                                    f"(image topics: {sorted(self.cameras) or 'none'})")
        if self.src.camera_filter:
            names = [c.name for c in self.cameras.values()]
            unknown = [n for n in self.src.camera_filter if n not in names]
            if unknown:
                yield BadRecord(str(self.path), f"cameras={self.src.camera_filter} names camera(s) {unknown} this file "
                                                f"does not have (cameras: {names})")
        for t, cam in self.cameras.items():
            if not self._wanted(t):
                continue
            where = f"{self.path} topic {t}"
            if cam.images == 0 and self.n_messages and self.counts is None:
                self.notes.append(f"camera {cam.name} ({t}) had no image before the first frame; left out")
                continue
            cal = self._calib(t)
            if cal is None:
                why = (f"its calibration topic {cam.calib_topic!r} has no valid message" if cam.calib_topic else
                       f"no CameraCalibration/CameraInfo topic shares its topic prefix or frame_id "
                       f"{cam.frame_id!r} (calibration topics: {sorted(self.calib_topics) or 'none'}); "
                       "pass calibration_topics={image_topic: calibration_topic}")
                yield BadRecord(where, f"camera {cam.name} has no calibration: {why}; camera left out")
                continue
            fid = self._frame_id(t)
            if not fid:
                yield BadRecord(where, f"camera {cam.name}: images and calibration have no frame_id; camera left out")
                continue
            if not self.tf.connected(v, fid):
                known = sorted(self.tf.frames())
                why = (f"vehicle frame {v!r} is not in the TF tree either (pass vehicle_frame=...)"
                       if v not in known else "no transform chain joins them")
                yield BadRecord(where, f"camera {cam.name}: frame id {fid!r} is not connected to {v!r} in the TF "
                                       f"tree ({why}; frames: {known}); camera left out")
                continue
            rig.append(t)
        self.rig = rig
        for t in rig:
            self.cameras[t].frame_id = self._frame_id(t)
        if self.src.world_frame:
            self.world = self.src.world_frame
        else:
            self.world = self._auto_world()
            if self.world is None and rig:
                self.notes.append(f"no world frame ({'/'.join(WORLD_CANDIDATES)}) connected to {v!r}: "
                                  "T_world_ego is identity and camera poses are unset")

    def _emit(self, g: _Group) -> Iterator[Frame | BadRecord]:
        rig = self.rig or []
        for t in list(g.images):
            if t not in rig:
                del g.images[t]
        if not rig:
            return
        if len(g.images) < len(rig):
            self.dropped_groups += 1
            for t in g.images:
                self.cameras[t].unpaired += 1
            return
        ts = min(i.stamp_ns for i in g.images.values())
        where = f"{self.path} frame at t={ts} ns"
        v = self.src.vehicle_frame
        try:
            T_world_ego = np.eye(4) if self.world is None else self.tf.lookup(self.world, v, ts)
            cams = [self._camera(t, g.images[t], where) for t in rig]
        except (TfLookupError, TritoolError, ValueError) as e:
            self.bad_frames += 1
            yield BadRecord(where, getattr(e, "message", None) or str(e))
            return
        for t in rig:
            self.cameras[t].used += 1
        self.last_frame_ts = ts
        yield Frame(scene=self.scene, frame_index=self.n_frames, timestamp_ns=ts, T_world_ego=T_world_ego,
                    cameras=cams, source_ref=where)
        self.n_frames += 1

    def _extra_json(self, topic: str, frame_id: str) -> str:
        key = (topic, frame_id)
        if key not in self._extra:  # the same few strings for every frame
            self._extra[key] = json.dumps({"topic": topic, "frame_id": frame_id}, sort_keys=True)
        return self._extra[key]

    def _camera(self, topic: str, img: _Img, where: str) -> CameraImage:
        cam = self.cameras[topic]
        cal = self._calib(topic)
        v = self.src.vehicle_frame
        try:
            T_ego_cam = self.tf.lookup(v, cam.frame_id, img.stamp_ns)
            T_world_ego = None if self.world is None else self.tf.lookup(self.world, v, img.stamp_ns)
        except TfLookupError as e:
            raise TritoolError(f"camera {cam.name}: {e}") from None
        if self.src.camera_axes == "flu":
            T_ego_cam = T_ego_cam @ T_WAYMOCAM_CVCAM
        if img.kind == "raw":
            if cal.width and cal.height and (cal.width, cal.height) != (img.width, img.height):
                raise TritoolError(f"camera {cam.name}: raw image is {img.width}x{img.height}, "
                                   f"calibration says {cal.width}x{cal.height}")
            try:
                data = raw_to_rgb8(img.data, img.width, img.height, img.encoding, img.step, img.bigendian)
            except ValueError as e:
                raise TritoolError(f"camera {cam.name}: {e}") from None
            fmt, w, h = "raw:rgb8", img.width, img.height
        else:
            data, fmt = img.data, _compressed_format(img.fmt, img.data)
            w, h = cal.width, cal.height
            if not (w and h):  # calibration without a size: read it from the image header
                w, h = check_encoded(data, fmt, f"camera {cam.name}")
        return CameraImage(
            name=cam.name,
            timestamp_ns=img.stamp_ns,
            image_bytes=data,
            image_format=fmt,
            width=int(w),
            height=int(h),
            K=cal.K.copy(),
            T_ego_cam=T_ego_cam,
            distortion_model=cal.model,
            distortion=cal.D.copy(),
            T_world_ego=T_world_ego,
            extra_json=self._extra_json(topic, cam.frame_id),
            source_ref=f"{self.path} topic {topic} t={img.stamp_ns}",
        )
