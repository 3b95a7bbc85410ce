"""The MCAP messages tritool reads, decoded into plain values: images, camera calibrations, transforms.

Schemas read:
  images        foxglove.CompressedImage, foxglove.RawImage, sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image
  calibration   foxglove.CameraCalibration (K row-major 9, D, distortion_model, width, height, frame_id,
                P row-major 12, R row-major 9), sensor_msgs/msg/CameraInfo (k, d, distortion_model, width,
                height, p, r); P and R are kept when they hold 12 / 9 finite values, not all zero
  transforms    foxglove.FrameTransform, foxglove.FrameTransforms, tf2_msgs/msg/TFMessage.
                Edges are parent <- child, translation + quaternion **x, y, z, w** (see tf_tree.py).

Messages come from three decoders (`mcap_protobuf`, `mcap_ros2`, `json`) as protobuf objects, ROS 2
objects or dicts; fields are read by name (`get_field`), whichever it is. Stamps are int64 ns.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tritool.data.sources.mcap.tf_tree import transform_from_xyzw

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


# ------------------------------------------------------------------------------- message accessors


def json_message(data) -> dict:
    return json.loads(bytes(data))  # message data is a memoryview into its chunk (mcap/read.py)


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


def stamp_ns(t) -> int:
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
class ImageMsg:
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
class Calibration:
    stamp_ns: int
    frame_id: str
    width: int
    height: int
    K: np.ndarray
    model: str
    D: np.ndarray
    P: np.ndarray | None = None  # 3x4 projection of the rectified image (ROS/Foxglove P), when given
    R: np.ndarray | None = None  # 3x3 rectification rotation (ROS/Foxglove R), when given


def decode_image(obj, family: str, kind: str, json_encoded: bool) -> ImageMsg:
    if family == "ros2":
        header = _get(obj, "header")
        stamp, frame_id = stamp_ns(_get(header, "stamp")), str(_get(header, "frame_id", "") or "")
    else:
        stamp, frame_id = stamp_ns(_get(obj, "timestamp")), str(_get(obj, "frame_id", "") or "")
    data = _bytes(_get(obj, "data"), json_encoded)
    if kind == "compressed":
        return ImageMsg(stamp, frame_id, data, kind, fmt=str(_get(obj, "format", "") or ""))
    return ImageMsg(stamp, frame_id, data, kind, width=int(_get(obj, "width", 0) or 0),
                height=int(_get(obj, "height", 0) or 0), encoding=str(_get(obj, "encoding", "") or ""),
                step=int(_get(obj, "step", 0) or 0), bigendian=bool(_get(obj, "is_bigendian", 0) or 0))


def calibration_key(obj, family: str) -> tuple:
    """What `decode_calibration` reads from a message, less its stamp (which it does not use): cameras publish
    the same calibration with every image, so equal keys can share one validated `Calibration`."""
    if family == "ros2":
        fid, K, D = _get(_get(obj, "header"), "frame_id"), _get(obj, "k"), _get(obj, "d")
        P, R = _get(obj, "p"), _get(obj, "r")
    else:
        fid, K, D = _get(obj, "frame_id"), _get(obj, "K"), _get(obj, "D")
        P, R = _get(obj, "P"), _get(obj, "R")
    return (fid, _get(obj, "width"), _get(obj, "height"), _get(obj, "distortion_model"),
            tuple(K or ()), tuple(D or ()), tuple(P or ()), tuple(R or ()))


def decode_calibration(obj, family: str) -> Calibration:
    if family == "ros2":
        header = _get(obj, "header")
        stamp, frame_id = stamp_ns(_get(header, "stamp")), str(_get(header, "frame_id", "") or "")
        K, D, P, R = _get(obj, "k"), _get(obj, "d"), _get(obj, "p"), _get(obj, "r")
    else:
        stamp, frame_id = stamp_ns(_get(obj, "timestamp")), str(_get(obj, "frame_id", "") or "")
        K, D, P, R = _get(obj, "K"), _get(obj, "D"), _get(obj, "P"), _get(obj, "R")
    K = np.asarray(list(K or []), dtype=np.float64)
    if K.shape != (9,):
        raise ValueError(f"K has {K.size} values, expected 9 (row-major 3x3)")
    K = K.reshape(3, 3)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K is not a valid camera matrix: {K.reshape(-1).tolist()}")
    model, dist = _distortion(str(_get(obj, "distortion_model", "") or ""), list(D or []))
    return Calibration(stamp, frame_id, int(_get(obj, "width", 0) or 0), int(_get(obj, "height", 0) or 0), K, model,
                       dist, _optional_matrix(P, (3, 4)), _optional_matrix(R, (3, 3)))


def _optional_matrix(values, shape: tuple[int, int]) -> np.ndarray | None:
    """Row-major values -> a matrix of `shape`, or None when absent, of another size, not finite or all zero
    (P and R are optional: many drivers leave them empty or zero). Whether one is usable is decided where
    it is used (mcap/camera.py)."""
    try:
        a = np.asarray(list(values or []), dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if a.size != shape[0] * shape[1] or not np.isfinite(a).all() or not a.any():
        return None
    return a.reshape(shape)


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


def decode_transforms(obj, schema_name: str, family: str) -> list[tuple[str, str, int, np.ndarray]]:
    """(parent, child, stamp_ns, T_parent_child) for each transform in a TF message."""
    out = []
    if schema_name == "foxglove.FrameTransform":
        items = [obj]
    else:
        items = list(_get(obj, "transforms", None) or [])
    for tr in items:
        if family == "ros2":
            header = _get(tr, "header")
            parent, stamp = str(_get(header, "frame_id", "") or ""), stamp_ns(_get(header, "stamp"))
            child = str(_get(tr, "child_frame_id", "") or "")
            body = _get(tr, "transform")
            t, q = _get(body, "translation"), _get(body, "rotation")
            has_q = q is not None
        else:
            parent, child = str(_get(tr, "parent_frame_id", "") or ""), str(_get(tr, "child_frame_id", "") or "")
            stamp = stamp_ns(_get(tr, "timestamp"))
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


# ------------------------------------------------------------------------------------ decoders

_DECODERS: dict[tuple, Any] = {}  # (message encoding, schema name, schema encoding, schema data) -> decoder


class Decoders:
    """Builds (and shares across files) the decoder of each channel's schema. One per unit: the
    libraries' factories are kept per file, as the adapter always did."""

    def __init__(self):
        self._factories = None

    def for_channel(self, channel, schema):
        # Decoders are pure functions of the schema, so one built for an earlier file (same message
        # encoding, schema name, encoding and text) is reused: building one (protobuf descriptor pools,
        # generated classes; ROS 2 msg parsing) costs more than reading a short log's messages.
        key = (channel.message_encoding, schema.name, schema.encoding, bytes(schema.data)) if schema else None
        if key is not None and key in _DECODERS:
            return _DECODERS[key]
        dec = self._new(channel, schema)
        if key is not None:
            if len(_DECODERS) >= 256:
                _DECODERS.clear()
            _DECODERS[key] = dec
        return dec

    def _new(self, channel, schema):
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
        # The CDR reader wants bytes; message data is a memoryview into its chunk (mcap/read.py).
        return lambda data: dec(bytes(data))

