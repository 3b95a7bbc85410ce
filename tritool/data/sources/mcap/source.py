"""MCAP logs (Foxglove protobuf / JSON schemas, ROS 2 CDR messages) -> multi-camera frames.

Read with the `mcap` library's summary and records (indexed files: chunk by chunk in log-time order through
`read.iter_indexed`, chunk CRCs checked; files without a summary: `read.iter_linear`) and its
decoders (`mcap_protobuf.decoder.DecoderFactory`, `mcap_ros2.decoder.DecoderFactory`; JSON via `json`).
Only the camera, calibration and TF topics are decoded; every other topic is skipped undecoded.

Schemas read:
  images        foxglove.CompressedImage, foxglove.RawImage, sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image
  calibration   foxglove.CameraCalibration (K row-major 9, D, distortion_model, width, height, frame_id, P, R),
                sensor_msgs/msg/CameraInfo (k, d, distortion_model, width, height, p, r)
  transforms    foxglove.FrameTransform, foxglove.FrameTransforms, tf2_msgs/msg/TFMessage, on any topic;
                topics named `.../tf_static` (or listed in `static_tf_topics`) hold static edges.
                Edges are parent <- child, translation + quaternion **x, y, z, w** (see tf_tree.py).

Conventions (SPEC §1):
  * Camera frames are taken to be OpenCV optical frames (x right, y down, z forward), the ROS
    `*_optical_frame` convention (REP 103/105), so T_ego_cam = TF(vehicle_frame <- camera frame_id).
    With `camera_axes="flu"` (frame x forward, y left, z up, e.g. a `camera_link` body frame) the adapter
    appends T_WAYMOCAM_CVCAM (same axes as Waymo cameras).
  * Vehicle frame: `vehicle_frame` (--vehicle-frame) when given; else base_link when it is in the TF tree;
    else the deepest common ancestor of the camera frames that lies below map / world / odom / earth (e.g.
    world -> odom -> chassis -> {cam_a, cam_b}: chassis). Per unit, the report (manifest source.units)
    says which (`vehicle_frame`, `vehicle_frame_rule`); no such frame -> one bad record naming --vehicle-frame.
  * T_world_ego = TF(world_frame <- vehicle_frame) at each image's own stamp (and at the frame timestamp
    for Frame.T_world_ego). world_frame defaults to the first of map / world / odom connected to the vehicle
    frame; with none, T_world_ego is identity, camera poses are None, and describe() says so.
  * Image and transform times are the message stamps (Foxglove `timestamp`, ROS `header.stamp`); a zero
    stamp falls back to the log time (counted in describe()).
  * Compressed images (JPEG/PNG) pass through unchanged; raw images are converted to `raw:rgb8`
    (rgb8, bgr8, rgba8, bgra8, mono8, mono16, 8UC1, 8UC3, 16UC1, bayer_*8, uyvy/yuv422, yuyv/yuv422_yuy2).
  * Rectified images: a topic with an `image_rect*` part, or (on a topic without `image_raw*`/`image_rect*`)
    a calibration whose D is zero and whose P[:, :3] differs from K, is stored with K = P[:, :3] and no
    distortion (and R, if not identity, applied to T_ego_cam); `image_raw*` topics and all others keep K
    and D as given. Each camera's extra_json records which (`intrinsics`, `intrinsics_rule`; mcap/camera.py).

Topic -> camera: every image topic is a camera (except topics with `depth` in their name, e.g.
image_transport `compressedDepth`, and topics whose channel metadata says what they were made from
(`tritool.derived_from`: eval-recon --mcap's recon/error images): listed as ignored unless named in
camera_map), named after its topic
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

One unit per MCAP file; scene = file stem (or `scene=` for a single file). Options: McapOptions (options.py:
vehicle_frame, world_frame, camera_map, calibration_topics, static_tf_topics, camera_axes, sync_tolerance_ms
(the CLI's --tolerance-ms), tf_tolerance_ms, lookahead_s, tf_wait_s, max_pending_mb, scene, cameras, scenes,
max_chunk_mb: decompressed chunk data held at once; larger is refused, see read.py).

Modules of this package: messages (schemas, decoding), pixels (raw pixels), topics (topic -> camera,
calibration pairing), tf (world frame, lookups a frame needs; tf_tree.py holds the tree), grouping (images ->
frames), camera (image + calibration -> CameraImage), unit (the pass), read (chunk reader), options.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Iterator

from tritool.data.frame import Frame
from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.data.sources.files import open_source_file
from tritool.data.sources.mcap.messages import calibration_key as _calibration_key  # noqa: F401 (tests)
from tritool.data.sources.mcap.messages import decode_transforms as _transforms  # noqa: F401 (tests)
from tritool.data.sources.mcap.messages import stamp_ns as _stamp_ns  # noqa: F401 (tests)
from tritool.data.sources.mcap.options import McapOptions
from tritool.data.sources.mcap.pixels import raw_to_rgb8
from tritool.data.sources.mcap.tf import WORLD_CANDIDATES
from tritool.data.sources.mcap.topics import camera_names_for, pair_calibrations
from tritool.data.sources.mcap.unit import UnitReader
from tritool.errors import TritoolError

MCAP_MAGIC = b"\x89MCAP0\r\n"

__all__ = ["McapOptions", "McapSource", "camera_names_for", "pair_calibrations", "raw_to_rgb8"]


# ------------------------------------------------------------------------------------- the source


class McapSource(Source):
    format = "mcap"

    Options = McapOptions

    def __init__(self, path: Path, options: McapOptions | None = None):
        super().__init__(path, options)
        o = self.options
        self.camera_filter = list(o.cameras) if o.cameras else None
        self.scene_filter = list(o.scenes) if o.scenes else None
        self.vehicle_frame = o.vehicle_frame  # None: chosen per unit (mcap/tf.py)
        self.world_frame = o.world_frame
        self.camera_map = o.camera_map
        self.calibration_topics = o.calibration_topics or {}
        self.static_tf_topics = list(o.static_tf_topics or ())
        self.camera_axes = o.camera_axes
        self.sync_tolerance_ns = int(o.sync_tolerance_ms * 1e6)
        self.tf_tolerance_ns = int(o.tf_tolerance_ms * 1e6)
        self.lookahead_ns = int(o.lookahead_s * 1e9)
        self.tf_wait_ns = int(o.tf_wait_s * 1e9)
        self.max_pending_bytes = int(o.max_pending_mb * 2**20)
        self.max_chunk_bytes = int(o.max_chunk_mb * 2**20)
        self.scene = o.scene
        self._stats: dict[str, dict] = {}  # per unit, filled by frames() in this process

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        if path.is_file():
            if path.suffix == ".mcap":
                return True
            try:
                with open_source_file(path, "MCAP log") as f:
                    return f.read(8) == MCAP_MAGIC
            except (OSError, TritoolError):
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
            "vehicle_frame": self.vehicle_frame or ("auto: base_link if in the TF tree, else the deepest common "
                                                    "ancestor of the camera frames below map/world/odom/earth "
                                                    "(per unit: units.<file>.vehicle_frame)"),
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
        reader = UnitReader(self, unit)
        try:
            yield from reader.run()
        finally:
            self._stats[unit.id] = reader.stats()
