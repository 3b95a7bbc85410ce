"""DGP SceneDataset (TRI's format, DDAD's): `<dataset>.json` -> scene JSONs -> samples -> datums.

Layout read (record facts: records.py):
    <root>/scene_dataset*.json (or any *.json with `scene_splits`; or pass the file itself)
        {metadata, scene_splits: {"<split>": {filenames: ["<scene dir>/scene_<sha>.json", ...]}}}
    <scene dir>/scene_<sha>.json   {name, samples: [{id{timestamp}, datum_keys, calibration_key}],
                                    data: [{key, id{name, timestamp}, datum{image | point_cloud}}]}
    <scene dir>/calibration/<calibration_key>.json   {names, intrinsics, extrinsics}
    <scene dir>/rgb/<CAMERA>/<ts>.jpg, <scene dir>/point_cloud/<LIDAR>/<ts>.npz (datum `filename`s)
Splits: "0" train, "1" val, "2" test, "3" train_overfit (DatasetSplit); a scene listed in several splits
(the shared sample is in train and val) is read once. One unit per scene file; unit id and scene name = its
folder relative to the root (the JSON's own `name` is often empty). `next_key`/`prev_key` are not followed
(wrong in the shared sample): a sample's datums are its `datum_keys`.

Conventions (SPEC §1): cameras are OpenCV already; T_ego_cam = the calibration's vehicle <- camera;
each image's T_world_ego = T_world_cam (its datum pose) @ inv(T_vehicle_cam), and datums stamped alike
must agree on it (1 cm / 0.1 deg: else calibration and poses do not belong together, a bad record).
Frame timestamp = the sample's; frame T_world_ego = the vehicle pose of a datum at that timestamp (the
point cloud's, else a camera's), else the frame takes its first camera's timestamp and pose (unit_report
`frame_pose` counts which). Timestamps: `timestamps` option, "auto" (default) reads a scene whose first
Timestamp lies past year 2200 as 100 ns ticks (DDAD's converter wrote ticks into the microsecond field:
read as written the shared scene is in year 2463 with 10 Hz samples 1 s apart) and any other as real time;
"100ns" / "as-written" force one reading. unit_report `timestamps` says which.

LiDAR depth (`lidar_depth`, default on): the sample's point cloud (`lidar`: its datum name, default the only
one), taken to world with its datum pose and into each camera with the camera's (so motion between the
sweep and the exposure is accounted for, per sweep), becomes the camera's depth PNG (geometry/depth.py:
nearest point per pixel, behind the camera or outside the image dropped; sources/lidar.py), LIDAR_DEPTH_SCALE m/unit;
points beyond 65535 units are left out, never clipped.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import ClassVar, Iterator

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import sniff_format
from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.data.sources.dgp.records import (calibration_table, camera_K, pose_T, read_points, ticks_are_100ns,
                                              timestamp_us)
from tritool.data.sources.files import read_json_file, read_record_file, relative_name_problem
from tritool.data.sources.lidar import LIDAR_DEPTH_SCALE, MAX_POINT_CLOUD_BYTES, lidar_depth_png
from tritool.data.sources.options import SourceOptions, option
from tritool.errors import TritoolError
from tritool.geometry.se3 import invert_T

SPLITS = {"0": "train", "1": "val", "2": "test", "3": "train_overfit"}
POSE_AGREEMENT_M, POSE_AGREEMENT_DEG = 0.01, 0.1
TIMESTAMP_RULES = ("auto", "100ns", "as-written")


@dataclass(frozen=True)
class DgpOptions(SourceOptions):
    """scenes: scene folder names; splits: train, val, test, train_overfit (or 0-3)."""

    cameras: tuple[str, ...] | None = option(None, cli="--cameras", help="camera datum names to keep (default all)")
    splits: tuple[str, ...] | None = option(None, help="dataset splits to read (default all, each scene once)")
    lidar_depth: bool = option(True, cli="--lidar-depth", help="project the point cloud into each camera as depth")
    lidar: str | None = option(None, help="the point-cloud datum to project (default: the only one)")
    timestamps: str = option("auto", help="auto | 100ns | as-written: how DatumId timestamps are read")

    SELECTION: ClassVar[tuple[str, ...]] = ("scenes", "splits")

    def check(self) -> None:
        if self.timestamps not in TIMESTAMP_RULES:
            raise TritoolError(f"{self.label('timestamps')} must be one of {', '.join(TIMESTAMP_RULES)}, "
                               f"got {self.timestamps!r}")
        names = {**SPLITS, **{v: v for v in SPLITS.values()}}
        unknown = [s for s in self.splits or () if s.lower() not in names]
        if unknown:
            raise TritoolError(f"{self.label('splits')}: unknown split(s) {unknown}; DGP splits are "
                               f"{', '.join(SPLITS.values())} (or 0-3)")


@dataclass
class _Sensor:
    """One datum of a sample with what its calibration and pose say."""

    name: str
    kind: str  # "image" | "point_cloud"
    timestamp_ns: int
    T_vehicle_sensor: np.ndarray  # calibration extrinsic
    T_world_sensor: np.ndarray  # datum pose
    T_world_vehicle: np.ndarray  # their combination: the vehicle pose at timestamp_ns
    datum: dict


def _split_name(key: str) -> str:
    return SPLITS.get(str(key), str(key).lower())


class DgpSource(Source):
    format = "dgp"
    Options = DgpOptions

    def __init__(self, path: Path, options: DgpOptions | None = None):
        super().__init__(path, options)
        self._calib: dict[Path, dict | BadRecord] = {}  # calibration file -> its table (this process)
        self._reports: dict[str, dict] = {}

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_calib"] = {}  # re-read in each worker, not pickled
        d.pop("_units", None)
        return d

    # ------------------------------------------------------------------------------------- layout
    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        if path.is_file():
            return path.suffix == ".json" and _is_dataset_json(path)
        return path.is_dir() and (any(path.glob("scene_dataset*.json"))
                                  or any(_is_dataset_json(p) for p in path.glob("*.json")))

    def dataset_json(self) -> Path:
        if self.path.is_file():
            return self.path
        found = sorted(self.path.glob("scene_dataset*.json")) or sorted(
            p for p in self.path.glob("*.json") if _is_dataset_json(p))
        if not found:
            raise TritoolError("no DGP dataset JSON (scene_dataset*.json, or a JSON with scene_splits)", self.path)
        if len(found) > 1:
            raise TritoolError(f"several DGP dataset JSONs ({', '.join(p.name for p in found)}); pass one of them "
                               "as SOURCE", self.path)
        return found[0]

    def shared_input_files(self) -> list[str]:
        return [str(self.dataset_json())]

    def _scene_files(self) -> list[str]:
        """The scene JSONs the dataset lists in the selected splits, each once, sorted (relative to the root)."""
        ds_path = self.dataset_json()
        ds = read_json_file(ds_path, "DGP dataset JSON")
        splits = ds.get("scene_splits") if isinstance(ds, dict) else None
        if not isinstance(splits, dict):
            raise TritoolError("expected an object with scene_splits", ds_path)
        wanted = {_split_name(s) for s in self.options.splits or ()}
        names = set()
        for key, split in splits.items():
            if wanted and _split_name(key) not in wanted:
                continue
            files = split.get("filenames") if isinstance(split, dict) else None
            if not isinstance(files, list):
                raise TritoolError(f"scene_splits[{key!r}] has no list of filenames", ds_path)
            for fn in files:
                bad = relative_name_problem(fn)
                if bad:
                    raise TritoolError(f"scene file name {fn!r} {bad}; scene files must lie inside the dataset "
                                       f"folder {ds_path.parent}", ds_path)
                names.add(str(PurePosixPath(fn)))
        if wanted and not names:
            raise TritoolError(f"no scenes in split(s) {sorted(wanted)}; the dataset has "
                               f"{sorted(_split_name(k) for k in splits)}", ds_path)
        return sorted(names)

    def units(self) -> list[Unit]:
        if getattr(self, "_units", None) is not None:
            return self._units
        root = self.dataset_json().parent
        files = self._scene_files()
        folders = Counter(str(PurePosixPath(f).parent) for f in files)
        units = []
        for fn in files:
            folder = str(PurePosixPath(fn).parent)
            uid = folder if folders[folder] == 1 and folder != "." else str(PurePosixPath(fn).with_suffix(""))
            units.append(Unit(id=uid, scenes=(uid,), files=(str(root / fn),)))
        if self.options.scenes:
            known = [u.id for u in units]
            unknown = sorted(set(self.options.scenes) - set(known))
            if unknown:
                raise TritoolError(f"unknown scene(s) {unknown}; this source has {known}", self.dataset_json())
            units = [u for u in units if u.id in self.options.scenes]
        out, cameras = [], set()
        for u in units:  # each unit lists every file it reads (ingest's fingerprint stats them)
            scene = self._scene(u)
            cameras |= {d["id"]["name"] for d in scene["data"].values() if "image" in d["datum"]}
            out.append(Unit(id=u.id, scenes=u.scenes, files=(u.files[0], *self._datum_files(u, scene))))
        unknown = sorted(set(self.options.cameras or ()) - cameras)
        if unknown:
            raise TritoolError(f"unknown camera(s) {unknown}; the scenes have {sorted(cameras)}", self.dataset_json())
        self._units = out
        return out

    def _scene(self, unit: Unit) -> dict:
        """The unit's scene JSON, checked for shape and with `data` indexed by key. Not kept: units() reads
        every scene once for its file list, frames() its own again (DDAD's 200 scenes held at once would take
        a few hundred MB of dicts)."""
        path = Path(unit.files[0])
        scene = read_json_file(path, "DGP scene JSON")
        if not (isinstance(scene, dict) and isinstance(scene.get("samples"), list)
                and isinstance(scene.get("data"), list)):
            raise TritoolError("expected a DGP scene: an object with lists samples and data", path)
        data = {}
        for i, d in enumerate(scene["data"]):
            ok = (isinstance(d, dict) and isinstance(d.get("key"), str) and isinstance(d.get("id"), dict)
                  and isinstance(d["id"].get("name"), str) and isinstance(d.get("datum"), dict))
            if not ok:
                raise TritoolError(f"data[{i}] is not a datum (key, id.name, datum)", path)
            if d["key"] in data:
                raise TritoolError(f"datum key {d['key']} is listed twice in data", path)
            data[d["key"]] = d
        return {"name": scene.get("name") or "", "samples": scene["samples"], "data": data}

    def _datum_files(self, unit: Unit, scene: dict) -> list[str]:
        """Calibration, image and (with lidar_depth) point-cloud files the scene's samples name."""
        folder = Path(unit.files[0]).parent
        out = set()
        for s in scene["samples"]:
            if isinstance(s, dict) and isinstance(s.get("calibration_key"), str):
                out.add(str(folder / "calibration" / f"{s['calibration_key']}.json"))
        for d in scene["data"].values():
            kind = "image" if "image" in d["datum"] else "point_cloud" if "point_cloud" in d["datum"] else None
            if kind == "image" and self.options.cameras and d["id"]["name"] not in self.options.cameras:
                continue
            if kind == "point_cloud" and not self.options.lidar_depth:
                continue
            fn = d["datum"][kind].get("filename") if kind and isinstance(d["datum"][kind], dict) else None
            if kind and relative_name_problem(fn) is None:
                out.add(str(folder / fn))
        return sorted(out)

    def describe(self) -> dict:
        d = {"format": self.format, "path": str(self.path), "dataset_json": str(self.dataset_json()),
             "conventions": "T_ego_cam = calibration extrinsic (vehicle <- camera); image T_world_ego = datum pose "
                            "(world <- camera) @ inv(T_ego_cam)"}
        if self.options.lidar_depth:
            d["depth"] = (f"LiDAR projected into each camera via world (point cloud and camera datum poses), nearest "
                          f"point per pixel, {LIDAR_DEPTH_SCALE} m per unit")
        return d

    def unit_report(self, unit: Unit) -> dict | None:
        return self._reports.get(unit.id)

    # ------------------------------------------------------------------------------------- frames
    def frames(self, unit: Unit) -> Iterator[Frame | BadRecord]:
        scene = self._scene(unit)
        path = Path(unit.files[0])
        samples = []
        for i, s in enumerate(scene["samples"]):
            ts = timestamp_us(s.get("id", {}).get("timestamp")) if isinstance(s, dict) and isinstance(
                s.get("id"), dict) else None
            if ts is None:
                yield BadRecord(f"{path} samples[{i}]", "sample has no id.timestamp (RFC 3339 text)")
                continue
            samples.append((ts, i, s))
        samples.sort(key=lambda x: (x[0], x[1]))
        rule = self.options.timestamps
        if rule == "auto":
            rule = "100ns" if samples and ticks_are_100ns(samples[0][0]) else "as-written"
        report = self._reports[unit.id] = {
            "scene_json": path.name, "name": scene["name"],
            "timestamps": ("100 ns ticks (the Timestamp fields hold 100 ns ticks written as microseconds)"
                           if rule == "100ns" else "as written (Timestamp = time)"),
            "frame_pose": Counter(), "depth": Counter()}
        ns_per_unit = 100 if rule == "100ns" else 1000
        for index, (ts, i, s) in enumerate(samples):
            yield from self._frame(unit, scene, path, index, i, s, ns_per_unit, report)
        report["frame_pose"] = dict(sorted(report["frame_pose"].items()))
        report["depth"] = dict(sorted(report["depth"].items()))

    def _calibration(self, path: Path) -> dict | BadRecord:
        if path not in self._calib:
            try:
                self._calib[path] = calibration_table(read_json_file(path, "DGP calibration"), str(path))
            except TritoolError as e:  # missing or unreadable: every sample naming it is a bad record
                self._calib[path] = BadRecord(e.where or str(path), e.message)
        return self._calib[path]

    def _frame(self, unit: Unit, scene: dict, path: Path, index: int, i: int, sample: dict, ns_per_unit: int,
               report: dict) -> Iterator[Frame | BadRecord]:
        where = f"{path} samples[{i}]"
        folder = path.parent
        keys, calib_key = sample.get("datum_keys"), sample.get("calibration_key")
        if not (isinstance(keys, list) and isinstance(calib_key, str) and relative_name_problem(calib_key) is None):
            yield BadRecord(where, "sample needs datum_keys (a list) and calibration_key")
            return
        calib_path = folder / "calibration" / f"{calib_key}.json"
        calib = self._calibration(calib_path)
        if isinstance(calib, BadRecord):
            yield BadRecord(calib.where, f"{calib.reason} (calibration of {where})")
            return
        datums = []
        for key in keys:
            d = scene["data"].get(key)
            if d is None:
                yield BadRecord(where, f"datum key {key} is not in the scene's data")
                return
            datums.append(d)
        cams, lidars = [], []
        for d in datums:
            kind = "image" if "image" in d["datum"] else "point_cloud" if "point_cloud" in d["datum"] else None
            if kind == "image" and (not self.options.cameras or d["id"]["name"] in self.options.cameras):
                cams.append(d)
            elif kind == "point_cloud":
                lidars.append(d)
        sensors: list[_Sensor] = []
        for d in sorted(cams, key=lambda d: d["id"]["name"]) + lidars:
            item = self._sensor(d, calib, calib_path, path, ns_per_unit)
            if isinstance(item, BadRecord):
                yield item
                return
            sensors.append(item)
        problem = _pose_disagreement(sensors)
        if problem:
            yield BadRecord(where, problem)
            return
        sample_ns = timestamp_us(sample["id"]["timestamp"]) * ns_per_unit
        lidar = self._lidar([s for s in sensors if s.kind == "point_cloud"], where)
        if isinstance(lidar, BadRecord):
            yield lidar
            return
        points = None
        if lidar is not None and self.options.lidar_depth:
            points = self._points(lidar, folder)
            if isinstance(points, BadRecord):
                yield points
                return
            report["depth"]["frames"] += 1
            report["depth"]["points"] += len(points)
        elif self.options.lidar_depth:
            report["depth"]["frames_without_point_cloud"] += 1
        images = []
        for sensor in sensors:
            if sensor.kind == "image":
                cam = self._camera_image(sensor, calib, folder, lidar, points, report)
                if isinstance(cam, BadRecord):
                    yield cam
                    return
                images.append(cam)
        if not images:
            return
        at_sample = sorted((s for s in sensors if s.timestamp_ns == sample_ns), key=lambda s: s is not lidar)
        if at_sample:  # the projected point cloud's first, else any datum's stamped at the sample's time
            frame_ns, frame_pose = sample_ns, at_sample[0].T_world_vehicle
            report["frame_pose"]["datum_at_sample_timestamp"] += 1
        else:
            first = min(images, key=lambda c: (c.timestamp_ns, c.name))
            frame_ns, frame_pose = first.timestamp_ns, first.T_world_ego
            report["frame_pose"]["first_camera"] += 1
        yield Frame(scene=unit.scenes[0], frame_index=index, timestamp_ns=frame_ns, T_world_ego=frame_pose,
                    cameras=images, source_ref=where)

    def _sensor(self, d: dict, calib: dict, calib_path: Path, path: Path, ns_per_unit: int) -> _Sensor | BadRecord:
        name = d["id"]["name"]
        kind = "image" if "image" in d["datum"] else "point_cloud"
        where = f"{path} datum {d['key']} ({name})"
        ts = timestamp_us(d["id"].get("timestamp"))
        if ts is None:
            return BadRecord(where, "datum has no id.timestamp (RFC 3339 text)")
        if name not in calib:
            return BadRecord(str(calib_path), f"no calibration for {name} (calibration names {sorted(calib)})")
        T_vehicle_sensor = calib[name][1]
        if isinstance(T_vehicle_sensor, BadRecord):
            return T_vehicle_sensor
        body = d["datum"][kind]
        T_world_sensor = pose_T(body.get("pose") if isinstance(body, dict) else None, where)
        if isinstance(T_world_sensor, BadRecord):
            return T_world_sensor
        return _Sensor(name, kind, ts * ns_per_unit, T_vehicle_sensor, T_world_sensor,
                       T_world_sensor @ invert_T(T_vehicle_sensor), d)

    def _lidar(self, clouds: list[_Sensor], where: str) -> _Sensor | BadRecord | None:
        """The point-cloud sensor of a sample whose points become depth (None: there is none)."""
        if self.options.lidar is not None:
            named = [c for c in clouds if c.name == self.options.lidar]
            if not named and self.options.lidar_depth:
                return BadRecord(where, f"no point cloud {self.options.lidar!r} (it has "
                                        f"{sorted(c.name for c in clouds)}): --source-option lidar")
            return named[0] if named else None
        if len(clouds) > 1 and self.options.lidar_depth:
            return BadRecord(where, f"several point clouds {sorted(c.name for c in clouds)}; name the one to "
                                    "project with --source-option lidar=NAME")
        return clouds[0] if clouds else None

    def _points(self, lidar: _Sensor, folder: Path) -> np.ndarray | BadRecord:
        body = lidar.datum["datum"]["point_cloud"]
        fn = body.get("filename")
        where = f"{folder} datum {lidar.datum['key']} ({lidar.name})"
        bad = relative_name_problem(fn)
        if bad:
            return BadRecord(where, f"point cloud filename {fn!r} {bad}")
        data = read_record_file(folder / fn, "point cloud", MAX_POINT_CLOUD_BYTES)
        return data if isinstance(data, BadRecord) else read_points(data, body.get("point_format"), str(folder / fn))

    def _camera_image(self, cam: _Sensor, calib: dict, folder: Path, lidar: _Sensor | None,
                      points: np.ndarray | None, report: dict) -> CameraImage | BadRecord:
        body = cam.datum["datum"]["image"]
        where = f"{folder} datum {cam.datum['key']} ({cam.name})"
        K = camera_K(calib[cam.name][0], f"{where}: calibration intrinsics")
        if isinstance(K, BadRecord):
            return K
        fn = body.get("filename")
        bad = relative_name_problem(fn)
        if bad:
            return BadRecord(where, f"image filename {fn!r} {bad}; image files must lie inside the scene folder")
        img_path = folder / fn
        data = read_record_file(img_path, "camera image")
        if isinstance(data, BadRecord):
            return data
        try:
            width, height = int(body.get("width") or 0), int(body.get("height") or 0)
        except (TypeError, ValueError):
            return BadRecord(where, f"image width/height {body.get('width')!r}x{body.get('height')!r} are not numbers")
        depth_bytes, extra = None, {}
        if points is not None and width > 0 and height > 0:
            T_lidar_cam = invert_T(lidar.T_world_sensor) @ cam.T_world_sensor  # camera -> LiDAR, through world
            made = lidar_depth_png(points, T_lidar_cam, K, width, height, where)
            if isinstance(made, BadRecord):
                return made
            depth_bytes, kept, beyond = made
            report["depth"]["pixels"] += kept
            report["depth"]["beyond_range"] += beyond
            extra["depth"] = {"from": lidar.name, "rule": "nearest LiDAR point per pixel", "pixels": kept}
        fmt = sniff_format(data)
        return CameraImage(name=cam.name, timestamp_ns=cam.timestamp_ns, image_bytes=data,
                           image_format=fmt or "unknown", width=width, height=height, K=K,
                           T_ego_cam=cam.T_vehicle_sensor, T_world_ego=cam.T_world_vehicle, depth_bytes=depth_bytes,
                           depth_scale=LIDAR_DEPTH_SCALE if depth_bytes is not None else 0.0,
                           extra_json=json.dumps(extra, sort_keys=True) if extra else "{}", source_ref=str(img_path))


def _pose_disagreement(sensors: list[_Sensor]) -> str | None:
    """Datums stamped alike must imply one vehicle pose (their pose @ inv(their extrinsic)); the first
    difference over POSE_AGREEMENT_M / POSE_AGREEMENT_DEG, as a sentence (None: they agree)."""
    first: dict[int, _Sensor] = {}
    for s in sensors:
        ref = first.setdefault(s.timestamp_ns, s)
        if ref is s:
            continue
        A, B = ref.T_world_vehicle, s.T_world_vehicle
        dt = float(np.linalg.norm(B[:3, 3] - A[:3, 3]))
        angle = float(np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
        if dt > POSE_AGREEMENT_M or angle > POSE_AGREEMENT_DEG:
            return (f"{s.name}'s pose and calibration put the vehicle {dt:.3f} m / {angle:.2f} deg from where "
                    f"{ref.name}'s do at the same timestamp: the calibration and the datum poses do not belong "
                    "together")
    return None


def _is_dataset_json(path: Path) -> bool:
    """A (small) JSON file whose top level has scene_splits: a DGP SceneDataset."""
    try:
        if not path.is_file() or path.stat().st_size > 64 * 2**20:
            return False
        value = read_json_file(path, "JSON")
    except (OSError, TritoolError):
        return False
    return isinstance(value, dict) and "scene_splits" in value
