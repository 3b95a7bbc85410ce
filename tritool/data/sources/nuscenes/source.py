"""nuScenes layout: `<root>/<version>/*.json` tables + `<root>/samples/CAM_*/` (and `sweeps/`).

Joins sample_data -> calibrated_sensor -> sensor (channel, modality) and sample_data -> ego_pose; does not
require `log`, `map`, `prev`/`next` or `sample_data.channel` (absent from trimmed tables).
nuScenes conventions: calibrated_sensor is ego<-sensor with quaternion **w, x, y, z**; ego_pose is
world<-ego, w, x, y, z; cameras are already OpenCV and images undistorted; timestamps are µs.
One unit per scene. Keyframes by default (one frame per `sample`); with sweeps=True every camera
image is used, grouped around the anchor camera's timestamps within `sweep_tolerance_ms`.

Frame timestamp and pose (SPEC §1 "one frame, one reference pose"): a frame is stamped with its sample's
timestamp (keyframes: the LIDAR_TOP sweep) or its anchor camera's (sweeps; `anchor_camera`, default
CAM_FRONT, else the first camera by name), and `Frame.T_world_ego` is the ego pose at that timestamp:
the anchor's own ego_pose row when it lies there (nuScenes keeps one per sample_data, at its timestamp),
else an ego_pose row exactly there, else the SE(3) interpolation (slerp + linear) of the rows just before
and after it when they are at most `MAX_POSE_GAP_US` apart; with none of these (trimmed tables) the frame
takes the anchor camera's timestamp and ego pose instead, never a pose from another time. unit_report()
counts which rule each frame used (`frame_pose`). Each image keeps its own ego_pose (`CameraImage.T_world_ego`).

Depth: `depth/<CAM>/<stem>.png` labels when the folder has them (tritool's synthetic layout); with
`lidar_depth` instead the frame's LIDAR_TOP sweep (its sample's keyframe sweep; with sweeps the one nearest the
frame within sweep_tolerance_ms): the `.pcd.bin` (float32 x, y, z, intensity, ring, in the LIDAR_TOP frame)
taken to world by its own calibrated_sensor and ego_pose and into each camera at that image's ego pose, then
sources/lidar.py (nearest point per pixel). A frame without a sweep gets no depth; unit_report() counts
`lidar_depth` frames, points and pixels.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import ClassVar, Iterator

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import sniff_format
from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.data.sources.files import read_json_file, read_record_file, read_source_file, relative_name_problem
from tritool.data.sources.lidar import LIDAR_DEPTH_SCALE, lidar_depth_png, read_lidar_bin
from tritool.data.sources.options import SourceOptions, option
from tritool.errors import TritoolError
from tritool.geometry.se3 import T_from_quat_wxyz, interpolate_T, invert_T

LIDAR_CHANNEL = "LIDAR_TOP"
REQUIRED_TABLES = ("sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose")
MAX_POSE_GAP_US = 100_000  # interpolate a frame's pose between ego poses at most 0.1 s apart (nuScenes: ~10 ms)
FORMATS = {"jpg": "jpeg", "jpeg": "jpeg", "png": "png"}


def find_version_dir(root: Path, version: str | None = None) -> Path:
    if version:
        d = root / version
        if not (d / "sample_data.json").exists():
            raise TritoolError(f"no sample_data.json in version folder {version!r}", d)
        return d
    found = sorted(p.parent for p in root.glob("*/sample_data.json"))
    if not found:
        raise TritoolError("no nuScenes version folder (*/sample_data.json) found", root)
    if len(found) > 1:
        raise TritoolError(f"several version folders {[p.name for p in found]}; pass --version", root)
    return found[0]


@dataclass(frozen=True)
class NuScenesOptions(SourceOptions):
    version: str | None = option(None, cli="--version", help="version folder (default: the only one)")
    sweeps: bool = option(False, cli="--sweeps", help="also use non-keyframe images (grouped by time)")
    cameras: tuple[str, ...] | None = option(None, cli="--cameras", help="camera channels to keep (default all)")
    sweep_tolerance_ms: float = option(50.0, help="sweeps: max distance of a camera's image from the anchor's")
    anchor_camera: str = option("CAM_FRONT", help="the camera whose timestamps frame the sweeps")
    lidar_depth: bool = option(False, cli="--lidar-depth", help="LIDAR_TOP sweeps projected into each camera as "
                                                                "its depth PNG (instead of depth/ labels)")

    ADDED: ClassVar[tuple[str, ...]] = ("lidar_depth",)  # after part records carried fingerprints

    def check(self) -> None:
        if self.sweep_tolerance_ms < 0:
            raise TritoolError(f"{self.label('sweep_tolerance_ms')} must be >= 0, got {self.sweep_tolerance_ms}")


class NuScenesSource(Source):
    format = "nuscenes"

    Options = NuScenesOptions

    def __init__(self, path: Path, options: NuScenesOptions | None = None):
        super().__init__(path, options)
        o = self.options
        self.version_dir = find_version_dir(self.path, o.version)
        self.sweeps = o.sweeps
        self.scene_filter = list(o.scenes) if o.scenes else None
        self.camera_filter = list(o.cameras) if o.cameras else None
        self.sweep_tolerance_ns = int(o.sweep_tolerance_ms * 1e6)
        self.anchor_camera = o.anchor_camera
        self._t = None
        self._pose_counts: dict[str, Counter] = {}  # unit id -> how each frame's pose was found (this process)
        self._depth_counts: dict[str, Counter] = {}  # unit id -> LiDAR depth counts (lidar_depth; this process)

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and any(path.glob("*/sample_data.json"))

    def shared_input_files(self) -> list[str]:
        """The tables every scene reads and the depth labels' scale (ingest's fingerprint stats them)."""
        return [*sorted(str(p) for p in self.version_dir.glob("*.json")), str(self.path / "depth" / "depth_info.json")]

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_t"] = None  # tables are re-read in each worker, not pickled
        d.pop("_pose_index_", None)
        d.pop("_depth_scale", None)
        d.pop("_by_scene", None)
        d.pop("_calib", None)
        d.pop("_has_depth", None)
        d.pop("_lidar_by_scene", None)
        return d

    # ---------------------------------------------------------------------------------------- tables
    def _table(self, name: str, required: bool = True) -> list[dict]:
        p = self.version_dir / f"{name}.json"
        if not p.exists():
            if required:
                raise TritoolError(f"missing nuScenes table {name}.json", self.version_dir)
            return []
        rows = _read_json(p)
        if not isinstance(rows, list):
            raise TritoolError("expected a JSON list of records", p)
        for i, r in enumerate(rows):
            if not (isinstance(r, dict) and isinstance(r.get("token"), str)):
                raise TritoolError(f"record {i} is not an object with a string 'token'", p)
        return rows

    @property
    def t(self) -> dict:
        if self._t is None:
            t = {name: {r["token"]: r for r in self._table(name)} for name in REQUIRED_TABLES}
            t["scene"] = {r["token"]: r for r in self._table("scene", required=False)}
            self._t = t
        return self._t

    def _check_filename(self, sd: dict) -> None:
        """A sample_data `filename` names a file inside the dataset root: relative, no `..` part, no NUL
        (tables are untrusted: `../../etc/passwd` or `/etc/passwd` would copy that file into the shards).
        Checked on the name, not the resolved path: the root's folders may be links to other disks."""
        fn = sd.get("filename")
        bad = relative_name_problem(fn)
        if bad:
            raise TritoolError(f"sample_data token {sd.get('token')}: filename {fn!r} {bad}; image files must lie "
                               f"inside the dataset root {self.path}", self.version_dir / "sample_data.json")

    def _scene_name(self, scene_token: str) -> str:
        rec = self.t["scene"].get(scene_token)
        return rec["name"] if rec and rec.get("name") else scene_token

    def _camera_sample_data(self) -> dict[str, list[dict]]:
        """scene name -> camera sample_data records (with channel resolved), sorted by timestamp.

        Computed once per process: full v1.0-trainval has ~2.6 M sample_data rows and 850 scenes."""
        if getattr(self, "_by_scene", None) is not None:
            return self._by_scene
        t = self.t
        by_scene = defaultdict(list)
        tokens_of = defaultdict(set)  # scene name -> scene tokens: two scenes of one name must not merge
        for sd in t["sample_data"].values():
            filename = sd.get("filename") if isinstance(sd.get("filename"), str) else ""
            cs = t["calibrated_sensor"].get(sd.get("calibrated_sensor_token"))
            channel = sd.get("channel")
            if cs is not None:
                sensor = t["sensor"].get(cs.get("sensor_token"), {})
                channel = channel or sensor.get("channel")
                modality = sensor.get("modality", "camera" if str(channel).startswith("CAM") else "")
                if modality != "camera":
                    continue
            elif not (channel or "").startswith("CAM") and "/CAM_" not in filename:
                continue
            if channel is None:  # calibration missing and no channel: take it from the file path
                channel = Path(filename).parent.name
            if self.camera_filter and channel not in self.camera_filter:
                continue
            if not self.sweeps and not sd.get("is_key_frame", False):
                continue
            sample = t["sample"].get(sd.get("sample_token"))
            if sample is None:
                continue
            self._check_filename(sd)
            name = self._scene_name(sample["scene_token"])
            tokens_of[name].add(sample["scene_token"])
            by_scene[name].append({**sd, "_channel": channel})
        for name, tokens in sorted(tokens_of.items()):
            if len(tokens) > 1:
                raise TritoolError(f"scene name {name!r} belongs to {len(tokens)} scenes (tokens "
                                   f"{', '.join(sorted(tokens))}); their frames would merge into one scene: give each "
                                   "scene its own name",
                                   self.version_dir / "scene.json")
        for v in by_scene.values():
            v.sort(key=lambda r: (r["timestamp"], r["_channel"]))
        self._by_scene = dict(by_scene)
        return self._by_scene

    # ------------------------------------------------------------------------------------ interface
    def units(self) -> list[Unit]:
        by_scene = self._camera_sample_data()
        names = sorted(by_scene)
        if self.scene_filter:
            unknown = sorted(set(self.scene_filter) - set(names))
            if unknown:
                raise TritoolError(f"unknown scene(s) {unknown}; this source has {names}", self.version_dir)
            names = [n for n in names if n in self.scene_filter]
        lidar = self._lidar_sample_data() if self.options.lidar_depth else {}
        return [
            Unit(id=n, scenes=(n,),
                 files=tuple(str(self.path / r["filename"]) for r in [*by_scene[n], *lidar.get(n, [])]))
            for n in names
        ]

    def _lidar_sample_data(self) -> dict[str, list[dict]]:
        """scene name -> LIDAR_TOP sample_data records (keyframes; with sweeps all), sorted by timestamp; once
        per process (lidar_depth only)."""
        if getattr(self, "_lidar_by_scene", None) is not None:
            return self._lidar_by_scene
        t = self.t
        by_scene = defaultdict(list)
        for sd in t["sample_data"].values():
            cs = t["calibrated_sensor"].get(sd.get("calibrated_sensor_token"))
            channel = sd.get("channel") or (t["sensor"].get(cs.get("sensor_token"), {}).get("channel") if cs else None)
            filename = sd.get("filename") if isinstance(sd.get("filename"), str) else ""
            if (channel or PurePosixPath(filename).parent.name) != LIDAR_CHANNEL:
                continue
            if not self.sweeps and not sd.get("is_key_frame", False):
                continue
            sample = t["sample"].get(sd.get("sample_token"))
            if sample is None or not isinstance(sd.get("timestamp"), int):
                continue
            self._check_filename(sd)
            by_scene[self._scene_name(sample["scene_token"])].append(sd)
        for v in by_scene.values():
            v.sort(key=lambda r: r["timestamp"])
        self._lidar_by_scene = dict(by_scene)
        return self._lidar_by_scene

    def describe(self) -> dict:
        return {
            "format": self.format,
            "path": str(self.path),
            "version": self.version_dir.name,
            "mode": "sweeps" if self.sweeps else "keyframes",
            **({"depth": f"{LIDAR_CHANNEL} projected into each camera via world (the sweep's and each image's ego "
                         f"pose), nearest point per pixel, {LIDAR_DEPTH_SCALE} m per unit"}
               if self.options.lidar_depth else {}),
        }

    def frames(self, unit: Unit) -> Iterator[Frame | BadRecord]:
        records = self._camera_sample_data()[unit.id]
        groups = self._group_sweeps(records) if self.sweeps else self._group_keyframes(records)
        counts = self._pose_counts[unit.id] = Counter()
        self._depth_counts[unit.id] = Counter()
        for index, (ts_us, sample_token, members, anchor) in enumerate(groups):
            yield from self._frame(unit.id, index, ts_us, sample_token, members, anchor, counts)

    def unit_report(self, unit: Unit) -> dict | None:
        counts = self._pose_counts.get(unit.id)
        if counts is None:
            return None
        report = {"frame_pose": dict(sorted(counts.items()))}
        if self.options.lidar_depth:
            report["lidar_depth"] = dict(sorted(self._depth_counts.get(unit.id, Counter()).items()))
        return report

    # ------------------------------------------------------------------------------------- grouping
    def _group_keyframes(self, records):
        by_sample = defaultdict(list)
        for r in records:
            by_sample[r["sample_token"]].append(r)
        groups = []
        for tok, members in by_sample.items():
            ts = self.t["sample"][tok]["timestamp"]
            members = sorted(members, key=lambda r: r["_channel"])
            anchor = next((r for r in members if r["_channel"] == self.anchor_camera), members[0])
            groups.append((ts, tok, members, anchor))
        return sorted(groups, key=lambda g: g[0])

    def _group_sweeps(self, records):
        by_channel = defaultdict(list)
        for r in records:
            by_channel[r["_channel"]].append(r)
        anchor = self.anchor_camera if self.anchor_camera in by_channel else sorted(by_channel)[0]
        groups = []
        for a in by_channel[anchor]:
            members = [a]
            for ch, rs in by_channel.items():
                if ch == anchor:
                    continue
                best = min(rs, key=lambda r: abs(r["timestamp"] - a["timestamp"]))
                if abs(best["timestamp"] - a["timestamp"]) * 1000 <= self.sweep_tolerance_ns:
                    members.append(best)
            if len(members) == len(by_channel):  # drop frames where a camera has no image in tolerance
                groups.append((a["timestamp"], a["sample_token"], sorted(members, key=lambda r: r["_channel"]), a))
        return groups

    # --------------------------------------------------------------------------------------- frames
    def _ego_pose(self, token: str, where: str) -> np.ndarray | BadRecord:
        rec = self.t["ego_pose"].get(token)
        if rec is None:
            return BadRecord(where, f"ego_pose token {token} not found in ego_pose.json")
        return _pose(rec, f"{self.version_dir / 'ego_pose.json'} token {token}")  # the record that is wrong

    def _calibration(self, cs: dict) -> tuple[np.ndarray, np.ndarray | BadRecord]:
        """K and T_ego_cam of a calibrated_sensor record, computed once per token (copies returned)."""
        if getattr(self, "_calib", None) is None:
            self._calib = {}
        hit = self._calib.get(cs["token"])
        if hit is None:
            K = np.asarray(cs.get("camera_intrinsic") or [], dtype=np.float64)
            T = _pose(cs, f"{self.version_dir / 'calibrated_sensor.json'} token {cs['token']}")
            hit = self._calib[cs["token"]] = (K, T)
        K, T = hit
        return K.copy(), (T if isinstance(T, BadRecord) else T.copy())

    def _frame(self, scene: str, index: int, ts_us: int, sample_token: str, members: list[dict], anchor: dict,
               counts: Counter):
        t = self.t
        tables = self.version_dir
        sample_data_json = str(tables / "sample_data.json")
        lidar = None
        if self.options.lidar_depth:
            lidar = self._lidar_sweep(scene, int(ts_us), sample_token)
            if isinstance(lidar, BadRecord):
                yield lidar
                return
        cams = []
        for sd in members:
            where = f"{sample_data_json} token {sd['token']}"
            cs = t["calibrated_sensor"].get(sd.get("calibrated_sensor_token"))
            if cs is None:
                yield BadRecord(where, f"calibrated_sensor token {sd.get('calibrated_sensor_token')} not found "
                                       f"in calibrated_sensor.json ({sd['_channel']})")
                return
            K, T_ego_cam = self._calibration(cs)
            if K.shape != (3, 3):
                yield BadRecord(f"{tables / 'calibrated_sensor.json'} token {cs['token']}",
                                f"camera_intrinsic is not 3x3 ({sd['_channel']})")
                return
            T_world_ego = self._ego_pose(sd.get("ego_pose_token"), where)
            for v in (T_ego_cam, T_world_ego):
                if isinstance(v, BadRecord):
                    yield v
                    return
            img_path = self.path / sd["filename"]
            data = read_record_file(img_path, "camera image")  # missing, unreadable, a FIFO or a device: bad record
            if isinstance(data, BadRecord):
                yield data
                return
            fmt = FORMATS.get(str(sd.get("fileformat", img_path.suffix.lstrip("."))).lower()) or sniff_format(data)
            extra = "{}"
            if not self.options.lidar_depth:
                depth_bytes, depth_scale = self._depth_for(sd["filename"])
            elif lidar is None:  # this frame has no sweep: no depth (never the depth/ labels instead)
                depth_bytes, depth_scale = None, 0.0
            else:  # the sweep through world into this camera at its own ego pose (motion between the two)
                width, height = int(sd.get("width") or 0), int(sd.get("height") or 0)
                made = lidar_depth_png(lidar[0], invert_T(lidar[1]) @ T_world_ego @ T_ego_cam, K, width, height,
                                       where) if width > 0 and height > 0 else (None, 0, 0)
                if isinstance(made, BadRecord):
                    yield made
                    return
                depth_bytes, kept, beyond = made
                depth_scale = LIDAR_DEPTH_SCALE if depth_bytes is not None else 0.0
                self._depth_counts[scene]["pixels"] += kept
                self._depth_counts[scene]["beyond_range"] += beyond
                extra = json.dumps({"depth": {"from": LIDAR_CHANNEL, "lidar_sample_data": lidar[2],
                                              "rule": "nearest LiDAR point per pixel", "pixels": kept}},
                                   sort_keys=True)
            cams.append(
                CameraImage(
                    name=sd["_channel"],
                    timestamp_ns=int(sd["timestamp"]) * 1000,
                    image_bytes=data,
                    image_format=fmt or "unknown",
                    width=int(sd.get("width") or 0),
                    height=int(sd.get("height") or 0),
                    K=K,
                    T_ego_cam=T_ego_cam,
                    distortion_model="none",
                    T_world_ego=T_world_ego,
                    depth_bytes=depth_bytes,
                    depth_scale=depth_scale,
                    extra_json=extra,
                    source_ref=str(img_path),
                )
            )
        if not cams:
            return
        anchor_cam = next(c for c, sd in zip(cams, members) if sd is anchor)
        ts_us, frame_pose, rule = self._frame_pose(int(ts_us), anchor, anchor_cam)
        counts[rule] += 1
        yield Frame(
            scene=scene,
            frame_index=index,
            timestamp_ns=ts_us * 1000,
            T_world_ego=frame_pose,
            cameras=cams,
            source_ref=f"{tables / 'sample.json'} token {sample_token}",
        )

    def _frame_pose(self, ts_us: int, anchor: dict, anchor_cam: CameraImage) -> tuple[int, np.ndarray, str]:
        """(timestamp µs, T_world_ego, rule) of a frame stamped ts_us (the rule: module docstring)."""
        own = self.t["ego_pose"].get(anchor.get("ego_pose_token"))
        if own is not None and own.get("timestamp") == ts_us:
            return ts_us, anchor_cam.T_world_ego, "anchor_ego_pose"
        stamps, rows = self._pose_index()
        i = int(np.searchsorted(stamps, ts_us, side="right"))
        if i > 0 and stamps[i - 1] == ts_us:  # the last such row, as a dict by timestamp would keep
            T = _pose(rows[i - 1], "ego_pose.json")
            if not isinstance(T, BadRecord):
                return ts_us, T, "ego_pose_at_timestamp"
        elif 0 < i < len(stamps) and stamps[i] - stamps[i - 1] <= MAX_POSE_GAP_US:
            T0, T1 = _pose(rows[i - 1], "ego_pose.json"), _pose(rows[i], "ego_pose.json")
            if not (isinstance(T0, BadRecord) or isinstance(T1, BadRecord)):
                alpha = (ts_us - int(stamps[i - 1])) / (int(stamps[i]) - int(stamps[i - 1]))
                return ts_us, interpolate_T(T0, T1, alpha), "interpolated"
        return int(anchor["timestamp"]), anchor_cam.T_world_ego, "anchor_camera_timestamp"

    def _pose_index(self) -> tuple[np.ndarray, list[dict]]:
        """ego_pose rows sorted by timestamp (stable: table order among equal stamps), built once per process."""
        if getattr(self, "_pose_index_", None) is None:
            rows = [r for r in self.t["ego_pose"].values() if isinstance(r.get("timestamp"), int)]
            stamps = np.fromiter((r["timestamp"] for r in rows), dtype=np.int64, count=len(rows))
            order = np.argsort(stamps, kind="stable")
            self._pose_index_ = (stamps[order], [rows[k] for k in order])
        return self._pose_index_

    def _lidar_sweep(self, scene: str, ts_us: int, sample_token: str):
        """(points (N, 3) in the LIDAR_TOP frame, T_world_lidar, sample_data token) of the frame's sweep: its
        sample's keyframe sweep, with sweeps the one nearest ts_us within sweep_tolerance_ms; None when it has
        none (counted); a BadRecord when it cannot be read."""
        counts = self._depth_counts.setdefault(scene, Counter())
        records = self._lidar_sample_data().get(scene, [])
        if self.sweeps:
            best = min(records, key=lambda r: abs(r["timestamp"] - ts_us), default=None)
            if best is not None and abs(best["timestamp"] - ts_us) * 1000 > self.sweep_tolerance_ns:
                best = None
        else:
            best = next((r for r in records if r.get("sample_token") == sample_token), None)
        if best is None:
            counts["frames_without_lidar"] += 1
            return None
        where = f"{self.version_dir / 'sample_data.json'} token {best['token']}"
        cs = self.t["calibrated_sensor"].get(best.get("calibrated_sensor_token"))
        if cs is None:
            return BadRecord(where, f"calibrated_sensor token {best.get('calibrated_sensor_token')} not found in "
                                    f"calibrated_sensor.json ({LIDAR_CHANNEL})")
        T_ego_lidar = _pose(cs, f"{self.version_dir / 'calibrated_sensor.json'} token {cs['token']}")
        T_world_ego = self._ego_pose(best.get("ego_pose_token"), where)
        for v in (T_ego_lidar, T_world_ego):
            if isinstance(v, BadRecord):
                return v
        points = read_lidar_bin(self.path / best["filename"])
        if isinstance(points, BadRecord):
            return points
        counts["frames"] += 1
        counts["points"] += len(points)
        return points, T_world_ego @ T_ego_lidar, best["token"]

    def _depth_for(self, filename: str) -> tuple[bytes | None, float]:
        """Optional depth labels beside the images (tritool's synthetic layouts): depth/<CAM>/<stem>.png
        with depth/depth_info.json giving metres per unit. Real nuScenes has none."""
        if getattr(self, "_has_depth", None) is None:  # looked up once, not for every image
            self._has_depth = (self.path / "depth" / "depth_info.json").exists()
        if not self._has_depth:
            return None, 0.0
        info = self.path / "depth" / "depth_info.json"
        if getattr(self, "_depth_scale", None) is None:
            info_json = _read_json(info)
            try:
                self._depth_scale = float(info_json["depth_scale_m_per_unit"])
            except (KeyError, TypeError, ValueError):
                raise TritoolError("expected an object with a number 'depth_scale_m_per_unit'", info) from None
        rel = Path(filename)
        p = self.path / "depth" / rel.parent.name / f"{rel.stem}.png"
        if not p.exists():
            return None, 0.0
        try:
            return read_source_file(p, "depth PNG"), self._depth_scale
        except OSError as e:
            raise TritoolError(f"cannot read depth PNG ({e.strerror or e})", p) from None


def _read_json(path: Path):
    """A table's (or depth_info.json's) value: files.read_json_file, worded for a table."""
    return read_json_file(path, "nuScenes table (a flat list of records)")


def _pose(rec: dict, where: str) -> np.ndarray | BadRecord:
    try:
        t = np.asarray(rec["translation"], dtype=np.float64)
        q = np.asarray(rec["rotation"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        return BadRecord(where, f"translation/rotation missing or not numeric ({e})")
    if t.shape != (3,) or q.shape != (4,):
        return BadRecord(where, f"translation must have 3 values and rotation 4 (w,x,y,z), got {t.shape}, {q.shape}")
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        return BadRecord(where, f"NaN/inf in translation {t.tolist()} or rotation {q.tolist()}")
    if not np.linalg.norm(q) >= 1e-6:  # normalised below; a (near) zero quaternion is no rotation at all
        return BadRecord(where, f"rotation {q.tolist()} (w, x, y, z) is a zero quaternion, not a rotation")
    return T_from_quat_wxyz(q, t)
