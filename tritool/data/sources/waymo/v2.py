"""Waymo Open Dataset v2: per-component Parquet files, one file per segment in each component folder.

    <root>/camera_image/<segment>.parquet        key.segment_context_name, key.frame_timestamp_micros,
                                                 key.camera_name, [CameraImageComponent].image (JPEG),
                                                 .pose.transform (16, world <- vehicle at exposure),
                                                 .pose_timestamp, .velocity.*, .rolling_shutter_params.*
    <root>/camera_calibration/<segment>.parquet  key.segment_context_name, key.camera_name,
                                                 [CameraCalibrationComponent].intrinsic.{f_u..k3},
                                                 .extrinsic.transform (16, vehicle <- camera, Waymo axes),
                                                 .width, .height, .rolling_shutter_direction
    <root>/vehicle_pose/<segment>.parquet        key.frame_timestamp_micros,
                                                 [VehiclePoseComponent].world_from_vehicle.transform (16)

Same conventions as waymo_v1 (T_ego_cam = extrinsic @ T_WAYMOCAM_CVCAM, plumb_bob intrinsics, camera
timestamp = pose_timestamp rounded to the microsecond, rolling shutter in extra_json). Frame T_world_ego
comes from vehicle_pose at the frame timestamp; without a vehicle_pose folder it is the first camera's
image pose (noted in describe()). One unit per segment.

Streaming: the camera_image file (~1 GB per real segment) is read with `ParquetFile.iter_batches` on the
needed columns; a first pass reads only the two small key columns to know which cameras each frame has,
so frames are emitted in timestamp order as soon as their rows have been seen (bounded memory when, as in
Waymo's files, rows are stored in timestamp order).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import sniff_format
from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.data.sources.files import check_source_file
from tritool.data.sources.options import SourceOptions, option
from tritool.data.sources.waymo.v1 import (CAMERA_IDS, calibration_extra, camera_name, check_camera_names,
                                           seconds_to_ns_us)
from tritool.errors import TritoolError
from tritool.geometry.camera import T_WAYMOCAM_CVCAM, make_K

IMG = "[CameraImageComponent]"
CAL = "[CameraCalibrationComponent]"
POSE = "[VehiclePoseComponent]"
K_SEG, K_TS, K_CAM = "key.segment_context_name", "key.frame_timestamp_micros", "key.camera_name"
INTRINSIC_FIELDS = ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")
POSE_COL = f"{POSE}.world_from_vehicle.transform"
OPTIONAL_IMAGE_COLS = {
    f"{IMG}.pose_timestamp": "pose_timestamp",
    f"{IMG}.rolling_shutter_params.shutter": "shutter",
    f"{IMG}.rolling_shutter_params.camera_trigger_time": "camera_trigger_time",
    f"{IMG}.rolling_shutter_params.camera_readout_done_time": "camera_readout_done_time",
    **{f"{IMG}.velocity.{k}_velocity.{a}": f"velocity.{k}.{a}" for k in ("linear", "angular") for a in "xyz"},
}


def _parquet(path: Path):
    import pyarrow.parquet as pq

    try:
        check_source_file(path, "Parquet file")  # a FIFO or device is refused, not opened
    except OSError as e:
        raise TritoolError(f"cannot open ({e.strerror or e})", path) from None
    try:
        # Buffered page reads, no pre-buffering: a huge row group is not read into memory at once.
        return pq.ParquetFile(str(path), buffer_size=8 << 20, pre_buffer=False)
    except OSError as e:
        raise TritoolError(f"cannot open ({e.strerror or 'not a Parquet file'})", path) from None
    except Exception as e:  # pyarrow raises ArrowInvalid for a corrupt footer
        raise TritoolError(f"not a readable Parquet file ({type(e).__name__}: {e})", path) from None


def _require(pf, path: Path, cols: list[str]) -> None:
    have = set(pf.schema_arrow.names)
    missing = [c for c in cols if c not in have]
    if missing:
        raise TritoolError(f"missing column(s) {missing} (has {sorted(have)})", path)


def _mat4(v, what: str, where: str) -> np.ndarray:
    a = np.asarray(v if v is not None else [], dtype=np.float64)
    if a.size != 16:
        raise TritoolError(f"{what} has {a.size} values, expected 16 (row-major 4x4)", where)
    return a.reshape(4, 4)


def read_vehicle_poses(path: str | Path) -> dict[int, np.ndarray]:
    """vehicle_pose component file -> {frame_timestamp_micros: T_world_ego (4, 4) float64}.

    The real files store the pose as float32[16]; it is widened to float64 as stored (not re-orthonormalised).
    """
    path = Path(path)
    pf = _parquet(path)
    _require(pf, path, [K_TS, POSE_COL])
    out: dict[int, np.ndarray] = {}
    try:
        for batch in pf.iter_batches(columns=[K_TS, POSE_COL], batch_size=4096):
            ts = batch.column(0).to_pylist()
            mats = batch.column(1).to_pylist()
            for t, m in zip(ts, mats):
                out[int(t)] = _mat4(m, "world_from_vehicle.transform", f"{path} timestamp {t}")
    except TritoolError:
        raise
    except Exception as e:
        raise TritoolError(f"corrupt Parquet data ({type(e).__name__}: {e})", path) from None
    return out


def read_calibrations(path: str | Path) -> dict[int, dict]:
    """camera_calibration component file -> {camera id: {K, distortion, T_ego_cam, width, height, extra}}."""
    path = Path(path)
    pf = _parquet(path)
    cols = [K_CAM] + [f"{CAL}.intrinsic.{k}" for k in INTRINSIC_FIELDS] + [
        f"{CAL}.extrinsic.transform", f"{CAL}.width", f"{CAL}.height"]
    optional = [c for c in [f"{CAL}.rolling_shutter_direction"] if c in pf.schema_arrow.names]
    _require(pf, path, cols)
    try:
        rows = pf.read(columns=cols + optional).to_pylist()
    except Exception as e:
        raise TritoolError(f"corrupt Parquet data ({type(e).__name__}: {e})", path) from None
    out = {}
    for r in rows:
        cid = int(r[K_CAM])
        where = f"{path} camera {camera_name(cid)}"
        intr = [r[f"{CAL}.intrinsic.{k}"] for k in INTRINSIC_FIELDS]
        if any(v is None for v in intr) or not r[f"{CAL}.width"] or not r[f"{CAL}.height"]:
            raise TritoolError("calibration has null intrinsic/width/height values", where)
        v = np.asarray(intr, dtype=np.float64)
        out[cid] = {
            "K": make_K(v[0], v[1], v[2], v[3]),
            "distortion": v[4:9].copy(),
            "T_ego_cam": _mat4(r[f"{CAL}.extrinsic.transform"], "extrinsic.transform", where) @ T_WAYMOCAM_CVCAM,
            "width": int(r[f"{CAL}.width"]),
            "height": int(r[f"{CAL}.height"]),
            "extra": calibration_extra(r.get(f"{CAL}.rolling_shutter_direction")),
        }
    return out


@dataclass(frozen=True)
class WaymoV2Options(SourceOptions):
    cameras: tuple[str, ...] | None = option(None, cli="--cameras", help="camera names to keep (default all five)")
    batch_rows: int = option(16, help="camera_image rows per Parquet read batch")

    def check(self) -> None:
        check_camera_names(self.cameras)
        if self.batch_rows < 1:
            raise TritoolError(f"{self.label('batch_rows')} must be 1 or more, got {self.batch_rows}")


class WaymoV2Source(Source):
    """Options: WaymoV2Options (scenes: segment names)."""

    format = "waymo-v2"
    Options = WaymoV2Options

    def __init__(self, path: Path, options: WaymoV2Options | None = None):
        super().__init__(path, options)
        self.camera_filter = list(self.options.cameras) if self.options.cameras else None
        self.segment_filter = list(self.options.scenes) if self.options.scenes else None  # a segment is a scene
        self.batch_rows = self.options.batch_rows
        self._notes: dict[str, list[str]] = {}

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and any((path / "camera_image").glob("*.parquet")) and (path / "camera_calibration").is_dir()

    def units(self) -> list[Unit]:
        segs = sorted(p.stem for p in (self.path / "camera_image").glob("*.parquet"))
        if self.segment_filter:
            unknown = sorted(set(self.segment_filter) - set(segs))
            if unknown:
                raise TritoolError(f"unknown segment(s) {unknown}", self.path / "camera_image")
            segs = [s for s in segs if s in self.segment_filter]
        out = []
        for s in segs:
            files = [self.path / c / f"{s}.parquet" for c in ("camera_image", "camera_calibration", "vehicle_pose")]
            out.append(Unit(id=s, scenes=(s,), files=tuple(str(f) for f in files if f.exists())))
        return out

    def describe(self) -> dict:
        d = {"format": self.format, "path": str(self.path), "cameras": self.camera_filter or list(CAMERA_IDS),
             "conventions": "T_ego_cam = extrinsic @ T_WAYMOCAM_CVCAM; camera timestamp = pose_timestamp (us)"}
        if any(self._notes.values()):
            d["notes"] = {k: v for k, v in self._notes.items() if v}
        return d

    def frames(self, unit: Unit) -> Iterator[Frame | BadRecord]:
        try:
            yield from self._frames(unit)
        except TritoolError as e:  # a whole segment that cannot be read: skippable under --skip-bad
            yield BadRecord(e.where or str(self.path), e.message)

    def _frames(self, unit: Unit) -> Iterator[Frame | BadRecord]:
        seg = unit.id
        img_path = self.path / "camera_image" / f"{seg}.parquet"
        cal_path = self.path / "camera_calibration" / f"{seg}.parquet"
        pose_path = self.path / "vehicle_pose" / f"{seg}.parquet"
        notes = self._notes.setdefault(seg, [])
        if not cal_path.exists():
            raise TritoolError(f"no camera_calibration/{seg}.parquet for this segment", img_path)
        calib = read_calibrations(cal_path)
        poses = read_vehicle_poses(pose_path) if pose_path.exists() else None
        if poses is None:
            notes.append("no vehicle_pose component: frame T_world_ego = first camera's image pose")

        pf = _parquet(img_path)
        need = [K_TS, K_CAM, f"{IMG}.image"]
        _require(pf, img_path, need)
        names = pf.schema_arrow.names
        pose_col = f"{IMG}.pose.transform" if f"{IMG}.pose.transform" in names else None
        optional = [c for c in OPTIONAL_IMAGE_COLS if c in names]
        try:
            keys = pf.read(columns=[K_TS, K_CAM])
        except Exception as e:
            raise TritoolError(f"corrupt Parquet data ({type(e).__name__}: {e})", img_path) from None
        expected: dict[int, set[int]] = {}
        for t, c in zip(keys.column(0).to_pylist(), keys.column(1).to_pylist()):
            if t is None or c is None:
                raise TritoolError("null key.frame_timestamp_micros / key.camera_name", img_path)
            if self.camera_filter and camera_name(c) not in self.camera_filter:
                continue
            expected.setdefault(int(t), set()).add(int(c))
        rig = sorted({c for cs in expected.values() for c in cs})
        for c in [c for c in rig if c not in calib]:
            yield BadRecord(f"{cal_path} camera {camera_name(c)}",
                            "camera has images but no calibration row: camera left out of this segment")
        rig = [c for c in rig if c in calib]
        if not rig:
            return
        order = sorted(expected)
        pending: dict[int, dict[int, CameraImage]] = {}
        next_i = 0
        index = 0
        cols = need + ([pose_col] if pose_col else []) + optional
        try:
            batches = pf.iter_batches(columns=cols, batch_size=self.batch_rows)
            for batch in batches:
                d = batch.to_pydict()
                for r in range(batch.num_rows):
                    ts, cid = int(d[K_TS][r]), int(d[K_CAM][r])
                    if cid not in rig:
                        continue
                    where = f"{img_path} timestamp {ts} camera {camera_name(cid)}"
                    pending.setdefault(ts, {})[cid] = self._camera(d, r, cid, calib[cid], ts, pose_col, optional, where)
                while next_i < len(order) and set(pending.get(order[next_i], {})) >= (expected[order[next_i]] & set(rig)):
                    ts = order[next_i]
                    next_i += 1
                    item = self._frame(seg, index, ts, pending.pop(ts, {}), rig, poses, img_path)
                    if isinstance(item, Frame):
                        index += 1
                    yield item
        except TritoolError:
            raise
        except Exception as e:  # corrupt pages, bad compression
            raise TritoolError(f"corrupt Parquet data ({type(e).__name__}: {str(e)[:200]})", img_path) from None
        for ts in order[next_i:]:  # rows that never completed (cannot happen unless the file lied)
            item = self._frame(seg, index, ts, pending.pop(ts, {}), rig, poses, img_path)
            if isinstance(item, Frame):
                index += 1
            yield item

    @staticmethod
    def _camera(d, r, cid, cal, ts_us, pose_col, optional, where) -> CameraImage:
        data = d[f"{IMG}.image"][r]
        if not data:
            raise TritoolError("empty [CameraImageComponent].image", where)
        T_world_ego = _mat4(d[pose_col][r], "pose.transform", where) if pose_col and d[pose_col][r] is not None else None
        extra = dict(cal["extra"])
        velocity = {}
        for col in optional:
            v = d[col][r]
            if v is None:
                continue
            key = OPTIONAL_IMAGE_COLS[col]
            if key.startswith("velocity."):
                velocity[key[len("velocity."):]] = v
            else:
                extra[key] = v
        if velocity:
            extra["velocity"] = velocity
        pose_ts = extra.get("pose_timestamp")
        return CameraImage(
            name=camera_name(cid),
            timestamp_ns=seconds_to_ns_us(pose_ts) if pose_ts is not None else ts_us * 1000,
            image_bytes=bytes(data),
            image_format=sniff_format(data) or "jpeg",
            width=cal["width"],
            height=cal["height"],
            K=cal["K"].copy(),
            T_ego_cam=cal["T_ego_cam"].copy(),
            distortion_model="plumb_bob",
            distortion=cal["distortion"].copy(),
            T_world_ego=T_world_ego,
            extra_json=json.dumps(extra, sort_keys=True),
            source_ref=where,
        )

    @staticmethod
    def _frame(seg, index, ts_us, cams: dict, rig, poses, img_path) -> Frame | BadRecord:
        where = f"{img_path} timestamp {ts_us}"
        missing = [camera_name(c) for c in rig if c not in cams]
        if missing:
            return BadRecord(where, f"frame has no image for camera(s) {missing}")
        cameras = [cams[c] for c in rig]
        if poses is None:
            T = cameras[0].T_world_ego
            if T is None:
                return BadRecord(where, "no vehicle_pose component and no camera pose for this frame")
        else:
            T = poses.get(ts_us)
            if T is None:
                return BadRecord(where, f"no vehicle_pose row at key.frame_timestamp_micros={ts_us}")
        return Frame(scene=seg, frame_index=index, timestamp_ns=ts_us * 1000, T_world_ego=np.array(T),
                     cameras=cameras, source_ref=where)
