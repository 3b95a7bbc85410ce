"""Write tritool Frames as an MCAP log: Foxglove protobuf or JSON, or ROS 2. The writer beside the reader:
eval-recon --mcap streams its frames through it (tritool.view.eval_mcap), and the synthetic sample data and
the tests write whole logs with `write_mcap`.

Layout written (what `McapSource` reads back with its defaults):
  /<cam>/image        foxglove.CompressedImage | sensor_msgs/msg/CompressedImage (JPEG/PNG bytes as given),
                      or foxglove.RawImage | sensor_msgs/msg/Image for `raw:rgb8` frames (`raw_encoding`)
  /<cam>/camera_info  foxglove.CameraCalibration | sensor_msgs/msg/CameraInfo, with every image
  /tf_static          one message at the first stamp: vehicle_frame <- "<cam>_optical_frame" (T_ego_cam of
                      the first frame), as foxglove.FrameTransforms | tf2_msgs/msg/TFMessage
  /tf                 world_frame <- vehicle_frame at every frame timestamp (Frame.T_world_ego) and every
                      camera timestamp (CameraImage.T_world_ego, when set), as foxglove.FrameTransform |
                      tf2_msgs/msg/TFMessage. Quaternions are written x, y, z, w.
Topic names are `image_topic` / `calibration_topic` with {cam} filled in. Log times equal the stamps. Camera extrinsics are taken as constant (first frame's).
`omit_calibration` / `omit_tf` (camera names) and `extra_messages` (raw records, protobuf/json only)
make broken logs for fault tests. `projection` / `rectification` (camera name -> 3x4 P / 3x3 R; default
[K | 0] and identity) write rectified-camera calibrations; `extra_static_tf` ((parent, child, T_parent_child)
triples) adds edges to /tf_static, for other TF tree shapes.

`static_tf_event`, `frame_events` and `McapOut` are the pieces: a writer that streams frames one at a
time (eval-recon's MCAP, tritool.view.eval_mcap) uses them, adding its own image topics with `image_event`.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from tritool.atomic import atomic_path
from tritool.data.frame import Frame
from tritool.geometry.se3 import R_to_quat_xyzw

ENCODINGS = ("protobuf", "json", "ros2")

_TIME = "builtin_interfaces/Time"
_SEP = "\n" + "=" * 80 + "\n"
_HEADER_DEFS = f"MSG: std_msgs/Header\n{_TIME} stamp\nstring frame_id{_SEP}MSG: {_TIME}\nint32 sec\nuint32 nanosec"
ROS2_MSGDEFS = {
    "sensor_msgs/msg/CompressedImage": f"std_msgs/Header header\nstring format\nuint8[] data{_SEP}{_HEADER_DEFS}",
    "sensor_msgs/msg/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
        f"uint8[] data{_SEP}{_HEADER_DEFS}"
    ),
    "sensor_msgs/msg/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\n"
        "float64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi"
        f"{_SEP}{_HEADER_DEFS}{_SEP}MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\n"
        "uint32 height\nuint32 width\nbool do_rectify"
    ),
    "tf2_msgs/msg/TFMessage": (
        f"geometry_msgs/TransformStamped[] transforms{_SEP}MSG: geometry_msgs/TransformStamped\n"
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform"
        f"{_SEP}{_HEADER_DEFS}{_SEP}MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n"
        f"geometry_msgs/Quaternion rotation{_SEP}MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
        f"{_SEP}MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1"
    ),
}


@dataclass
class RawMessage:
    """A message written as-is (fault tests: unknown schemas, hand-made broken payloads)."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    data: bytes
    log_time_ns: int


def _sec_nsec(ns: int) -> tuple[int, int]:
    return int(ns) // 1_000_000_000, int(ns) % 1_000_000_000


def _tf_dict(parent: str, child: str, T: np.ndarray, stamp_ns: int) -> dict:
    T = np.asarray(T, dtype=np.float64)
    x, y, z, w = R_to_quat_xyzw(T[:3, :3])
    return {"parent": parent, "child": child, "stamp": int(stamp_ns), "t": T[:3, 3].tolist(),
            "q_xyzw": [float(x), float(y), float(z), float(w)]}


class McapOut:
    """One MCAP writer behind the three encodings: emit(kind, topic, fields, log_time) for the event kinds
    `frame_events` makes. `channel_metadata` (topic -> {key: value}) goes on those topics' channel records
    (protobuf/json only)."""

    def __init__(self, stream, encoding: str, compression: str, chunk_size: int,
                 channel_metadata: dict[str, dict[str, str]] | None = None):
        from mcap.writer import CompressionType
        from mcap.writer import Writer as McapWriter

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self.encoding = encoding
        self.channel_metadata = dict(channel_metadata or {})
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, object] = {}
        if encoding == "ros2":
            from mcap_ros2.writer import Writer as Ros2Writer

            if self.channel_metadata:
                raise ValueError("channel_metadata needs encoding 'protobuf' or 'json'")
            self.ros2 = Ros2Writer(stream, chunk_size=chunk_size, compression=comp)
            self.w = None
        else:
            self.ros2 = None
            self.w = McapWriter(stream, chunk_size=chunk_size, compression=comp)
            self.w.start(profile="", library="tritool write_mcap")

    def finish(self):
        (self.ros2 or self.w).finish()

    def raw(self, m: RawMessage):
        if self.w is None:
            raise ValueError("extra_messages need encoding 'protobuf' or 'json'")
        key = f"raw:{m.topic}"
        if key not in self._channels:
            sid = self.w.register_schema(m.schema_name, m.schema_encoding, m.schema_data) if m.schema_name else 0
            self._channels[key] = self.w.register_channel(m.topic, m.message_encoding, sid)
        self.w.add_message(self._channels[key], m.log_time_ns, m.data, m.log_time_ns)

    def emit(self, kind: str, topic: str, f: dict, log_time: int):
        getattr(self, f"_{self.encoding}")(kind, topic, f, int(log_time))

    # ---------------------------------------------------------------------------------- protobuf
    def _protobuf(self, kind, topic, f, log_time):
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
        from mcap_protobuf.schema import register_schema

        def stamp(msg, ns):
            msg.timestamp.seconds, msg.timestamp.nanos = _sec_nsec(ns)

        def fill_tf(m, d):
            stamp(m, d["stamp"])
            m.parent_frame_id, m.child_frame_id = d["parent"], d["child"]
            m.translation.x, m.translation.y, m.translation.z = d["t"]
            m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = d["q_xyzw"]

        if kind == "image":
            msg = CompressedImage(frame_id=f["frame_id"], data=f["data"], format=f["format"])
            stamp(msg, f["stamp"])
        elif kind == "raw":
            msg = RawImage(frame_id=f["frame_id"], width=f["width"], height=f["height"], encoding=f["encoding"],
                           step=f["step"], data=f["data"])
            stamp(msg, f["stamp"])
        elif kind == "calib":
            msg = CameraCalibration(frame_id=f["frame_id"], width=f["width"], height=f["height"],
                                    distortion_model=f["model"], D=f["D"], K=f["K"], R=f["R"], P=f["P"])
            stamp(msg, f["stamp"])
        elif kind == "tfs":
            msg = FrameTransforms()
            for d in f["transforms"]:
                fill_tf(msg.transforms.add(), d)
        else:  # single tf
            msg = FrameTransform()
            fill_tf(msg, f["transforms"][0])
        if topic not in self._channels:
            sid = register_schema(self.w, type(msg))
            self._channels[topic] = self.w.register_channel(topic, "protobuf", sid,
                                                            self.channel_metadata.get(topic, {}))
        self.w.add_message(self._channels[topic], log_time, msg.SerializeToString(), log_time)

    # -------------------------------------------------------------------------------------- json
    def _json(self, kind, topic, f, log_time):
        def ts(ns):
            s, n = _sec_nsec(ns)
            return {"sec": s, "nsec": n}

        def tf(d):
            return {"timestamp": ts(d["stamp"]), "parent_frame_id": d["parent"], "child_frame_id": d["child"],
                    "translation": dict(zip("xyz", d["t"])), "rotation": dict(zip("xyzw", d["q_xyzw"]))}

        if kind == "image":
            name = "foxglove.CompressedImage"
            obj = {"timestamp": ts(f["stamp"]), "frame_id": f["frame_id"], "format": f["format"],
                   "data": base64.b64encode(f["data"]).decode()}
        elif kind == "raw":
            name = "foxglove.RawImage"
            obj = {"timestamp": ts(f["stamp"]), "frame_id": f["frame_id"], "width": f["width"],
                   "height": f["height"], "encoding": f["encoding"], "step": f["step"],
                   "data": base64.b64encode(f["data"]).decode()}
        elif kind == "calib":
            name = "foxglove.CameraCalibration"
            obj = {"timestamp": ts(f["stamp"]), "frame_id": f["frame_id"], "width": f["width"], "height": f["height"],
                   "distortion_model": f["model"], "D": f["D"], "K": f["K"], "R": f["R"], "P": f["P"]}
        elif kind == "tfs":
            name = "foxglove.FrameTransforms"
            obj = {"transforms": [tf(d) for d in f["transforms"]]}
        else:
            name = "foxglove.FrameTransform"
            obj = tf(f["transforms"][0])
        if topic not in self._channels:
            schema = json.dumps({"title": name, "type": "object"}).encode()
            sid = self.w.register_schema(name, "jsonschema", schema)
            self._channels[topic] = self.w.register_channel(topic, "json", sid, self.channel_metadata.get(topic, {}))
        self.w.add_message(self._channels[topic], log_time, json.dumps(obj).encode(), log_time)

    # -------------------------------------------------------------------------------------- ros2
    def _ros2(self, kind, topic, f, log_time):
        def header(ns, frame_id):
            s, n = _sec_nsec(ns)
            return {"stamp": {"sec": s, "nanosec": n}, "frame_id": frame_id}

        if kind == "image":
            name = "sensor_msgs/msg/CompressedImage"
            obj = {"header": header(f["stamp"], f["frame_id"]), "format": f["format"], "data": f["data"]}
        elif kind == "raw":
            name = "sensor_msgs/msg/Image"
            obj = {"header": header(f["stamp"], f["frame_id"]), "height": f["height"], "width": f["width"],
                   "encoding": f["encoding"], "is_bigendian": 0, "step": f["step"], "data": f["data"]}
        elif kind == "calib":
            name = "sensor_msgs/msg/CameraInfo"
            obj = {"header": header(f["stamp"], f["frame_id"]), "height": f["height"], "width": f["width"],
                   "distortion_model": f["model"], "d": f["D"], "k": f["K"], "r": f["R"], "p": f["P"],
                   "binning_x": 0, "binning_y": 0,
                   "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
        else:
            name = "tf2_msgs/msg/TFMessage"
            obj = {"transforms": [
                {"header": header(d["stamp"], d["parent"]), "child_frame_id": d["child"],
                 "transform": {"translation": dict(zip("xyz", d["t"])), "rotation": dict(zip("xyzw", d["q_xyzw"]))}}
                for d in f["transforms"]]}
        if name not in self._schemas:
            self._schemas[name] = self.ros2.register_msgdef(name, ROS2_MSGDEFS[name])
        self.ros2.write_message(topic, self._schemas[name], obj, log_time=log_time, publish_time=log_time)


def _raw_payload(rgb: bytes, w: int, h: int, encoding: str) -> tuple[bytes, int]:
    a = np.frombuffer(rgb, dtype=np.uint8).reshape(h, w, 3)
    if encoding == "rgb8":
        return bytes(rgb), w * 3
    if encoding == "bgr8":
        return a[..., ::-1].tobytes(), w * 3
    if encoding == "rgba8":
        return np.concatenate([a, np.full((h, w, 1), 255, np.uint8)], axis=2).tobytes(), w * 4
    raise ValueError(f"raw_encoding must be rgb8, bgr8 or rgba8, got {encoding!r}")


@dataclass(frozen=True)
class McapLayout:
    """Frame and topic names of a written log (module doc); `projection` / `rectification` as write_mcap's."""

    vehicle_frame: str = "base_link"
    world_frame: str = "map"
    camera_frame_suffix: str = "_optical_frame"
    image_topic: str = "/{cam}/image"
    calibration_topic: str = "/{cam}/camera_info"
    raw_encoding: str = "rgb8"
    omit_calibration: frozenset = frozenset()
    omit_tf: frozenset = frozenset()
    projection: dict | None = None
    rectification: dict | None = None

    def camera_frame(self, cam: str) -> str:
        return f"{cam}{self.camera_frame_suffix}"


Event = tuple[int, int, str, str, dict]  # (log_time, order within a stamp, kind, topic, fields) for McapOut.emit


def static_tf_event(first: Frame, layout: McapLayout, extra_static_tf: Iterable[tuple[str, str, np.ndarray]] = ()
                    ) -> list[Event]:
    """/tf_static at the first stamp of `first`: vehicle <- each camera's optical frame (its T_ego_cam), plus
    `extra_static_tf` edges; [] when there are none."""
    t0 = min([first.timestamp_ns] + [c.timestamp_ns for c in first.cameras])
    statics = [_tf_dict(layout.vehicle_frame, layout.camera_frame(c.name), c.T_ego_cam, t0)
               for c in first.cameras if c.name not in layout.omit_tf]
    statics += [_tf_dict(parent, child, T, t0) for parent, child, T in extra_static_tf]
    return [(t0, 0, "tfs", "/tf_static", {"transforms": statics})] if statics else []


def image_event(c, topic: str, frame_id: str, data: bytes, image_format: str, order: int = 3) -> Event:
    """A CompressedImage (JPEG/PNG bytes as given) of camera image `c`'s stamp on `topic`."""
    return (c.timestamp_ns, order, "image", topic, {"stamp": c.timestamp_ns, "frame_id": frame_id,
                                                    "format": image_format, "data": bytes(data)})


def frame_events(fr: Frame, layout: McapLayout) -> list[Event]:
    """One frame's events: /tf (world <- vehicle) at the frame and each camera stamp, and per camera its
    calibration and image, unsorted."""
    events: list[Event] = []
    poses = {int(fr.timestamp_ns): fr.T_world_ego}
    for c in fr.cameras:
        if c.T_world_ego is not None:
            poses[int(c.timestamp_ns)] = c.T_world_ego
    for ts, T in sorted(poses.items()):
        events.append((ts, 1, "tf", "/tf", {"transforms": [_tf_dict(layout.world_frame, layout.vehicle_frame, T, ts)]}))
    for c in fr.cameras:
        fid = layout.camera_frame(c.name)
        K = np.asarray(c.K, dtype=np.float64).reshape(3, 3)
        P = np.asarray((layout.projection or {}).get(c.name, np.concatenate([K, np.zeros((3, 1))], axis=1)),
                       dtype=np.float64).reshape(3, 4)
        R = np.asarray((layout.rectification or {}).get(c.name, np.eye(3)), dtype=np.float64).reshape(3, 3)
        model = c.distortion_model if c.distortion_model != "none" else "none"
        if c.name not in layout.omit_calibration:
            events.append((c.timestamp_ns, 2, "calib", layout.calibration_topic.format(cam=c.name), {
                "stamp": c.timestamp_ns, "frame_id": fid, "width": int(c.width), "height": int(c.height),
                "model": model, "D": np.asarray(c.distortion, dtype=np.float64).reshape(-1).tolist(),
                "K": K.reshape(-1).tolist(), "R": R.reshape(-1).tolist(), "P": P.reshape(-1).tolist()}))
        if c.image_format.startswith("raw:"):
            if c.image_format != "raw:rgb8":
                raise ValueError(f"camera {c.name}: cannot write {c.image_format} (only raw:rgb8)")
            data, step = _raw_payload(c.image_bytes, c.width, c.height, layout.raw_encoding)
            events.append((c.timestamp_ns, 3, "raw", layout.image_topic.format(cam=c.name), {
                "stamp": c.timestamp_ns, "frame_id": fid, "width": int(c.width), "height": int(c.height),
                "encoding": layout.raw_encoding, "step": step, "data": data}))
        else:
            events.append(image_event(c, layout.image_topic.format(cam=c.name), fid, c.image_bytes, c.image_format))
    return events


def write_mcap(
    frames: list[Frame],
    path: str | Path,
    encoding: str = "protobuf",
    *,
    vehicle_frame: str = "base_link",
    world_frame: str = "map",
    camera_frame_suffix: str = "_optical_frame",
    image_topic: str = "/{cam}/image",
    calibration_topic: str = "/{cam}/camera_info",
    raw_encoding: str = "rgb8",
    compression: str = "zstd",
    chunk_size: int = 1 << 20,
    omit_calibration: Iterable[str] = (),
    omit_tf: Iterable[str] = (),
    extra_messages: Iterable[RawMessage] = (),
    projection: dict[str, np.ndarray] | None = None,
    rectification: dict[str, np.ndarray] | None = None,
    extra_static_tf: Iterable[tuple[str, str, np.ndarray]] = (),
) -> Path:
    """Write `frames` (one scene, increasing timestamps) to `path` atomically; returns the path."""
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    layout = McapLayout(vehicle_frame, world_frame, camera_frame_suffix, image_topic, calibration_topic, raw_encoding,
                        frozenset(omit_calibration), frozenset(omit_tf), projection, rectification)
    extra = sorted(extra_messages, key=lambda m: m.log_time_ns)
    events = static_tf_event(frames[0], layout, extra_static_tf)
    for fr in frames:
        events += frame_events(fr, layout)
    events.sort(key=lambda e: (e[0], e[1]))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as stream:
            out = McapOut(stream, encoding, compression, chunk_size)
            for log_time, _, kind, topic, fields in events:
                while extra and extra[0].log_time_ns <= log_time:
                    out.raw(extra.pop(0))
                out.emit(kind, topic, fields, log_time)
            for m in extra:
                out.raw(m)
            out.finish()
    return path
