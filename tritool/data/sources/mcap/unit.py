"""One MCAP file (a unit) read in one pass: channels, messages, the unit's rig, frames.

Messages stream in log-time order (mcap/read.py); only the camera, calibration and TF topics are decoded
(mcap/messages.py). Images wait in `PendingFrames` (mcap/grouping.py) until their frame is settled and its
transforms have arrived; the rig (the cameras of this unit's frames) is fixed at the first frame, and each
frame is built from the TF tree (tf_tree, mcap/tf.py) and the cameras' calibrations (mcap/camera.py).
The rules and options are documented in mcap/source.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.sources.base import BadRecord, Unit
from tritool.data.sources.files import open_source_file
from tritool.data.sources.mcap.camera import Pinhole, camera_image, extra_json, pinhole_for
from tritool.data.sources.mcap.grouping import Group, PendingFrames
from tritool.data.sources.mcap.messages import (
    CALIB_SCHEMAS,
    IMAGE_SCHEMAS,
    ROS1_NAMES,
    TF_SCHEMAS,
    Calibration,
    Decoders,
    ImageMsg,
    calibration_key,
    decode_calibration,
    decode_image,
    decode_transforms,
    json_message,
)
from tritool.data.sources.mcap.read import ChunkTooLarge, iter_indexed, iter_linear
from tritool.data.sources.mcap.tf import WORLD_CANDIDATES, auto_world, choose_vehicle_frame, needed_chains
from tritool.data.sources.mcap.topics import camera_names_for, derived_from, is_depth_topic, pair_calibrations
from tritool.data.sources.mcap.tf_tree import TfLookupError, TfTree
from tritool.errors import TritoolError
from tritool.geometry.camera import T_WAYMOCAM_CVCAM
from tritool.geometry.se3 import make_T

if TYPE_CHECKING:
    from tritool.data.sources.mcap.source import McapSource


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


class UnitReader:
    def __init__(self, src: McapSource, unit: Unit):
        self.src = src
        self.unit = unit
        self.path = Path(unit.files[0])
        self.scene = unit.scenes[0] if unit.scenes else self.path.stem
        self.tf = TfTree(tolerance_ns=src.tf_tolerance_ns)
        self.channels: dict[int, _Channel] = {}
        self.cameras: dict[str, _Camera] = {}  # by image topic
        self.calibs: dict[str, Calibration] = {}  # calibration topic -> latest valid message
        self._calib_by_key: dict[str, tuple[tuple, Calibration]] = {}  # topic -> (calibration_key, its value)
        # image topic -> (calibration, frame id, camera model, extra_json): worked out once per calibration value
        self._pinholes: dict[str, tuple[Calibration, str, Pinhole, str]] = {}
        self.calib_topics: set[str] = set()
        self.rig: list[str] | None = None  # image topics of the cameras in this unit's frames
        self.excluded: set[str] = set()
        self.world: str | None = None
        # Given (--vehicle-frame), else chosen with the rig (tf.choose_vehicle_frame); rule: why, in words.
        self.vehicle: str | None = src.vehicle_frame
        self.vehicle_rule = "given (--vehicle-frame / vehicle_frame=)" if src.vehicle_frame else ""
        self._vehicle_guess: tuple[tuple, str | None] | None = None
        self.pending = PendingFrames(src.sync_tolerance_ns, src.lookahead_ns, src.tf_wait_ns, src.max_pending_bytes)
        self.n_frames = 0
        self.n_messages = 0
        self.counts: dict[int, int] | None = None
        self.ignored: dict[str, str] = {}
        self.notes: list[str] = []
        self.dropped_groups = 0
        self.bad_frames = 0
        self.stamp_fallbacks = 0
        self.decoders = Decoders()

    # ----------------------------------------------------------------------------------- stats
    def stats(self) -> dict:
        return {
            "scene": self.scene,
            "frames": self.n_frames,
            "messages_read": self.n_messages,
            "vehicle_frame": self.vehicle,
            "vehicle_frame_rule": self.vehicle_rule,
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
            "max_pending_images": self.pending.max_images,
            "ignored_topics": dict(sorted(self.ignored.items())),
            "notes": self.notes,
        }

    # ------------------------------------------------------------------------------------ main
    def run(self) -> Iterator[Frame | BadRecord]:
        from mcap.reader import make_reader

        try:
            f = open_source_file(self.path, "MCAP log")
        except OSError as e:
            yield BadRecord(str(self.path), f"cannot open ({e.strerror or e})")
            return
        except TritoolError as e:  # a FIFO or device in the log's place
            yield BadRecord(str(self.path), e.message)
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
                messages = iter_indexed(f, summary, topics=wanted, validate_crcs=True,
                                        max_chunk_bytes=self.src.max_chunk_bytes)
            else:
                f.seek(0)
                # Linear pass in file order (no index, so no log-time merge): never loads the whole file.
                messages = iter_linear(f, validate_crcs=True, max_chunk_bytes=self.src.max_chunk_bytes)
            it = iter(messages)
            while True:
                try:
                    schema, channel, message = next(it)
                except StopIteration:
                    break
                except Exception as e:  # corrupt chunk, CRC mismatch, truncated record, bad compression
                    yield from self._drain(force=True)
                    # A chunk over the size limit is not damage: say so, so the user raises the limit
                    # instead of hunting for a corrupt file.
                    what = ("MCAP chunk over the size limit" if isinstance(e, ChunkTooLarge)
                            else "MCAP truncated or corrupt")
                    yield BadRecord(
                        str(self.path),
                        f"{what} after {self.n_messages} messages "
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
            elif is_depth_topic(channel.topic):  # image_transport compressedDepth, depth cameras
                skip = f"{name} (depth image; name it in camera_map to read it anyway)"
            elif derived_from(channel.metadata):  # eval-recon's reconstructions beside the camera images
                skip = f"{name} (made from {derived_from(channel.metadata)}; name it in camera_map to read it anyway)"
            elif self.counts is not None and self.counts.get(channel.id, 1) == 0:
                skip = f"{name} (no messages)"
        if skip is not None:
            info.kind = None
            self.ignored[channel.topic] = skip
            return
        if not info.problem:
            if enc == "json" and info.family == "foxglove":
                info.json = True
                info.decoder = json_message
            elif (info.family == "foxglove" and enc == "protobuf") or (info.family == "ros2" and enc == "cdr"):
                try:
                    info.decoder = self.decoders.for_channel(channel, schema)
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
                img = decode_image(obj, info.family, info.subkind, info.json)
            elif info.kind == "calib":
                key = calibration_key(obj, info.family)
                seen = self._calib_by_key.get(channel.topic)
                cal = seen[1] if seen is not None and seen[0] == key else decode_calibration(obj, info.family)
                self._calib_by_key[channel.topic] = (key, cal)
            else:
                tfs = decode_transforms(obj, info.schema_name, info.family)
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

    def _add_image(self, topic: str, img: ImageMsg):
        if not self.pending.add(topic, img):
            self.cameras[topic].late += 1

    # ------------------------------------------------------------------------------- emitting
    def _wanted(self, topic: str) -> bool:
        f = self.src.camera_filter
        return topic not in self.excluded and (not f or self.cameras[topic].name in f)

    def _needed_chains(self) -> list[tuple[str, str]] | None:
        """The lookups the next frame needs (None: the vehicle frame cannot be told yet)."""
        topics = self.rig if self.rig is not None else [t for t in self.cameras if self._wanted(t)]
        v = self._vehicle()
        if v is None:
            return None
        world = self.world if self.rig is not None else (self.src.world_frame or auto_world(self.tf, v))
        return needed_chains(v, [self._frame_id(t) for t in topics], world)

    def _vehicle(self) -> str | None:
        """The vehicle frame: given, or fixed with the rig; before that, what the TF tree says so far."""
        if self.vehicle is not None or self.rig is not None:
            return self.vehicle
        frames = tuple(self._frame_id(t) for t in self.cameras if self._wanted(t))
        key = (self.tf.version, frames)
        if self._vehicle_guess is None or self._vehicle_guess[0] != key:
            self._vehicle_guess = (key, choose_vehicle_frame(self.tf, list(frames), self.src.world_frame)[0])
        return self._vehicle_guess[1]

    def _frame_id(self, topic: str) -> str:
        cam = self.cameras[topic]
        if cam.frame_id:
            return cam.frame_id
        cal = self._calib(topic)
        return cal.frame_id if cal is not None else ""

    def _calib(self, topic: str) -> Calibration | None:
        cam = self.cameras[topic]
        if cam.calib_topic:
            return self.calibs.get(cam.calib_topic)
        if cam.frame_id:  # pair by frame id when no topic shares a prefix
            hits = [(t, c) for t, c in self.calibs.items() if c.frame_id == cam.frame_id]
            if len(hits) == 1:
                cam.calib_topic = hits[0][0]
                return hits[0][1]
        return None

    def _ready(self, g: Group) -> bool:
        if not self.pending.settled(g):
            return False
        if self.pending.waited_out(g):
            return True
        chains = self._needed_chains()
        if chains is None:
            return False
        last = g.last
        for target, source in chains:
            if not self.tf.connected(target, source) or not self.tf.covers(target, source, last):
                return False
        return True

    def _drain(self, force: bool) -> Iterator[Frame | BadRecord]:
        while self.pending.groups:
            g = self.pending.groups[0]
            if not (force or self.pending.over_budget() or self._ready(g)):
                return
            self.pending.pop()
            self.tf.prune(g.anchor - self.src.sync_tolerance_ns - self.src.tf_tolerance_ns - 1_000_000_000)
            if self.rig is None:
                yield from self._decide_rig()
            yield from self._emit(g)
            if self.rig is not None and not self.rig:
                self.pending.clear()
                return

    def _decide_rig(self) -> Iterator[BadRecord]:
        """Fix the unit's cameras and vehicle frame once, at the first frame: drop (and report) the unusable
        cameras. Reports come in camera order."""
        usable: dict[str, str] = {}  # topic -> frame id, for cameras with a usable calibration
        problems: dict[str, BadRecord] = {}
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
            usable[t] = ""
            if cam.images == 0 and self.n_messages and self.counts is None:
                self.notes.append(f"camera {cam.name} ({t}) had no image before the first frame; left out")
                del usable[t]
                continue
            cal = self._calib(t)
            if cal is None:
                why = (f"its calibration topic {cam.calib_topic!r} has no valid message" if cam.calib_topic else
                       f"no CameraCalibration/CameraInfo topic shares its topic prefix or frame_id "
                       f"{cam.frame_id!r} (calibration topics: {sorted(self.calib_topics) or 'none'}); "
                       "pass calibration_topics={image_topic: calibration_topic}")
                problems[t] = BadRecord(where, f"camera {cam.name} has no calibration: {why}; camera left out")
                continue
            try:
                pinhole_for(t, cal)
            except ValueError as e:
                problems[t] = BadRecord(where, f"camera {cam.name}: {e}; camera left out")
                continue
            fid = self._frame_id(t)
            if not fid:
                problems[t] = BadRecord(where, f"camera {cam.name}: images and calibration have no frame_id; "
                                               "camera left out")
                continue
            usable[t] = fid
        if self.vehicle is None:
            fids = [f for t, f in usable.items() if t not in problems]
            self.vehicle, self.vehicle_rule = choose_vehicle_frame(self.tf, fids, self.src.world_frame)
            if self.vehicle is None and fids:
                yield from problems.values()
                known = sorted(self.tf.frames())
                yield BadRecord(str(self.path), f"cannot tell the vehicle frame: {self.vehicle_rule} (frames: {known});"
                                                " pass --vehicle-frame")
                self.rig = []
                return
        v = self.vehicle
        rig = []
        for t, fid in usable.items():
            if t in problems:
                yield problems[t]
                continue
            if not self.tf.connected(v, fid):
                known = sorted(self.tf.frames())
                why = (f"vehicle frame {v!r} is not in the TF tree either" if v not in known
                       else "no transform chain joins them")
                cam = self.cameras[t]
                yield BadRecord(f"{self.path} topic {t}",
                                f"camera {cam.name}: frame id {fid!r} is not connected to {v!r} in the TF tree ({why}; "
                                f"frames: {known}; --vehicle-frame names the vehicle frame); camera left out")
                continue
            rig.append(t)
        self.rig = rig
        for t in rig:
            self.cameras[t].frame_id = self._frame_id(t)
        if self.src.world_frame:
            self.world = self.src.world_frame
        elif v is not None:
            self.world = auto_world(self.tf, v)
            if self.world is None and rig:
                self.notes.append(f"no world frame ({'/'.join(WORLD_CANDIDATES)}) connected to {v!r}: "
                                  "T_world_ego is identity and camera poses are unset")

    def _emit(self, g: Group) -> Iterator[Frame | BadRecord]:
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
        v = self.vehicle
        try:
            T_world_ego = np.eye(4) if self.world is None else self.tf.lookup(self.world, v, ts)
            cams = [self._camera(t, g.images[t], where) for t in rig]
        except (TfLookupError, TritoolError, ValueError) as e:
            self.bad_frames += 1
            yield BadRecord(where, getattr(e, "message", None) or str(e))
            return
        for t in rig:
            self.cameras[t].used += 1
        self.pending.last_frame_ts = ts
        yield Frame(scene=self.scene, frame_index=self.n_frames, timestamp_ns=ts, T_world_ego=T_world_ego,
                    cameras=cams, source_ref=where)
        self.n_frames += 1

    def _pinhole(self, topic: str, cal: Calibration, frame_id: str) -> tuple[Pinhole, str]:
        """The camera model and extra_json of a topic's images, worked out once per calibration value."""
        hit = self._pinholes.get(topic)
        if hit is None or hit[0] is not cal or hit[1] != frame_id:
            try:
                ph = pinhole_for(topic, cal)
            except ValueError as e:
                raise TritoolError(f"camera {self.cameras[topic].name} (topic {topic}): {e}") from None
            hit = self._pinholes[topic] = (cal, frame_id, ph, extra_json(topic, frame_id, ph))
        return hit[2], hit[3]

    def _camera(self, topic: str, img: ImageMsg, where: str) -> CameraImage:
        cam = self.cameras[topic]
        cal = self._calib(topic)
        pinhole, extra = self._pinhole(topic, cal, cam.frame_id)
        v = self.vehicle
        try:
            T_ego_cam = self.tf.lookup(v, cam.frame_id, img.stamp_ns)
            T_world_ego = None if self.world is None else self.tf.lookup(self.world, v, img.stamp_ns)
        except TfLookupError as e:
            raise TritoolError(f"camera {cam.name}: {e}") from None
        if self.src.camera_axes == "flu":
            T_ego_cam = T_ego_cam @ T_WAYMOCAM_CVCAM
        if pinhole.R is not None:  # the rectified image's camera: rotated by R from the optical frame
            T_ego_cam = T_ego_cam @ make_T(pinhole.R.T, np.zeros(3))
        return camera_image(cam.name, img, cal, pinhole, T_ego_cam, T_world_ego, extra,
                            f"{self.path} topic {topic} t={img.stamp_ns}")
