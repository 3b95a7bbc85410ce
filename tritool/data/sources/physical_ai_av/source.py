"""The PhysicalAI-AV adapter: one unit per clip (scene = clip id), frames at `rate_hz` across the 7 cameras.

Reading a clip (layout and sources: package docstring):

1. its chunk from clip_index.parquet; its cameras' intrinsics and extrinsics from the chunk's calibration
   tables; its egomotion from the egomotion chunk zip;
2. per camera, the frame timestamps (member `frame_timestamps`, column `timestamp`, us) and the video (member
   `video`, opened as a stream inside the zip, `data/video.py`): frame i of the MP4 is row i of the
   timestamps (devkit video.py); the counts must agree, the timestamps must increase;
3. frame times t_k = t_0 + k / rate_hz from the first time every camera has a frame to the last; at each,
   each camera's nearest frame within `sync_tolerance_ms` (the devkit picks the closest frame *before* a
   time; nearest is the deliberate difference), a frame lacking one is a bad record (--skip-bad skips it);
4. decode forward through the chosen frames (seeking past gaps), re-encode each as JPEG (quality
   `jpeg_quality`, default 95; `image_storage=raw` stores raw RGB instead) on `encode_threads` threads
   while the next frame decodes;
5. ego poses: the frame's `T_world_ego` at t_k and each image's at its own timestamp, interpolated (slerp +
   linear) between the egomotion samples around it, never extrapolated.

A video frame has no source bytes: what a shard holds is a re-encode, and every image's extra_json says so
(`stored_as`, `jpeg_quality`, the video frame index and pts).
"""

from __future__ import annotations

import json
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import encode_jpeg
from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.data.sources.options import SourceOptions, option
from tritool.data.sources.physical_ai_av.calibration import (EGOMOTION_COLUMNS, EXTRINSICS_COLUMNS,
                                                             INTRINSICS_COLUMNS, PIXEL_CENTRE_SHIFT,
                                                             CameraCalibration, Egomotion, camera_calibrations)
from tritool.data.sources.physical_ai_av.layout import ChunkZip, Layout, read_table
from tritool.data.video import VideoFrames
from tritool.errors import TritoolError

STORAGE = ("jpeg", "raw")
# Frames decoded ahead of the one being handed to ingest, per camera: their JPEG encodes run meanwhile.
ENCODE_AHEAD = 2


@dataclass(frozen=True)
class PhysicalAIAVOptions(SourceOptions):
    cameras: tuple[str, ...] | None = option(None, cli="--cameras", help="cameras to keep (default all 7)")
    rate_hz: float = option(10.0, cli="--rate", help="frames per second taken from the 30 fps videos")
    sync_tolerance_ms: float = option(20.0, cli="--tolerance-ms",
                                      help="max distance of a camera's frame from the frame time")
    image_storage: str = option("jpeg", help="jpeg (re-encoded video frames) or raw (raw:rgb8, 3 bytes a pixel)")
    jpeg_quality: int = option(95, help="JPEG quality of the re-encoded video frames (1-100)")
    encode_threads: int = option(2, help="threads re-encoding frames while the next ones decode")
    decode_threads: int = option(0, help="FFmpeg decoder threads per video (0: FFmpeg's choice)")

    def check(self) -> None:
        if not (self.rate_hz > 0):
            raise TritoolError(f"{self.label('rate_hz')} must be positive, got {self.rate_hz}")
        if self.sync_tolerance_ms < 0:
            raise TritoolError(f"{self.label('sync_tolerance_ms')} must be >= 0, got {self.sync_tolerance_ms}")
        if self.image_storage not in STORAGE:
            raise TritoolError(f"{self.label('image_storage')} must be one of {', '.join(STORAGE)}, "
                               f"got {self.image_storage!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise TritoolError(f"{self.label('jpeg_quality')} must be 1-100, got {self.jpeg_quality}")
        if self.encode_threads < 0 or self.decode_threads < 0:
            raise TritoolError(f"{self.label('encode_threads')} and {self.label('decode_threads')} must be >= 0")


class MissingFeature(TritoolError):
    """A clip lacks one of its files (a camera's video or timestamps): the clip is a bad record."""


class _Camera:
    """One camera of one clip while it is read: timestamps, calibration, the video's frame stream."""

    def __init__(self, name: str, cal: CameraCalibration, ts_us: np.ndarray, video: VideoFrames, zipf: ChunkZip,
                 member: str):
        self.name, self.cal, self.ts_us, self.video, self.zip, self.member = name, cal, ts_us, video, zipf, member

    def close(self) -> None:
        self.video.close()
        self.zip.close()


def nearest_frames(ts_us: np.ndarray, times_us: np.ndarray, tolerance_us: float) -> np.ndarray:
    """Index of the nearest of `ts_us` (ascending) to each of `times_us`; -1 where it is farther than
    tolerance_us. A tie goes to the earlier frame."""
    j = np.searchsorted(ts_us, times_us)
    lo, hi = np.clip(j - 1, 0, len(ts_us) - 1), np.clip(j, 0, len(ts_us) - 1)
    pick = np.where(np.abs(ts_us[hi] - times_us) < np.abs(times_us - ts_us[lo]), hi, lo)
    return np.where(np.abs(ts_us[pick] - times_us) <= tolerance_us, pick, -1)


def frame_times(first_us: int, last_us: int, rate_hz: float) -> np.ndarray:
    """first_us + k / rate_hz (rounded to whole us) up to last_us."""
    step = 1e6 / rate_hz
    n = int(np.floor((last_us - first_us) / step + 1e-9)) + 1 if last_us >= first_us else 0
    return first_us + np.round(np.arange(n) * step).astype(np.int64)


class PhysicalAIAVSource(Source):
    format = "physical-ai-av"

    Options = PhysicalAIAVOptions

    def __init__(self, path: Path, options: PhysicalAIAVOptions | None = None):
        super().__init__(path, options)
        self.layout = Layout(self.path)
        have = self.layout.cameras()
        o = self.options
        if o.cameras:
            unknown = [c for c in o.cameras if c not in have]
            if unknown:
                raise TritoolError(f"{o.label('cameras')}: unknown camera(s) {unknown}; the dataset has {have}",
                                   self.path)
            self.camera_names = [c for c in have if c in o.cameras]
        else:
            self.camera_names = have
        if not self.camera_names:
            raise TritoolError("features.csv lists no camera features", self.path)
        if o.scenes:
            unknown = [s for s in o.scenes if s not in self.layout.clip_chunks]
            if unknown:
                raise TritoolError(f"{o.label('scenes')}: unknown clip(s) {unknown[:5]}"
                                   f"{' ...' if len(unknown) > 5 else ''} (clip_index.parquet lists "
                                   f"{len(self.layout.clip_chunks)} valid clips)", self.path)
        self._counts: dict[str, Counter] = {}

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and (path / "clip_index.parquet").is_file() and (path / "camera").is_dir()

    # ---------------------------------------------------------------------------------------- units
    def _chunk_files(self, chunk: int) -> list[Path]:
        files = [self.layout.chunk_file(c, chunk) for c in self.camera_names]
        files += [self.layout.chunk_file(k, chunk) for k in ("egomotion", "camera_intrinsics", "sensor_extrinsics")]
        return files

    def units(self) -> list[Unit]:
        clips = sorted(self.layout.clip_chunks)
        if self.options.scenes:
            clips = [c for c in clips if c in set(self.options.scenes)]
        return [Unit(id=clip, scenes=(clip,), files=tuple(str(f) for f in self._chunk_files(chunk)),
                     info={"chunk": chunk}) for clip, chunk in ((c, self.layout.clip_chunks[c]) for c in clips)]

    def shared_input_files(self) -> list[str]:
        return [str(p) for p in (self.path / "clip_index.parquet", self.path / "features.csv") if p.exists()]

    def describe(self) -> dict:
        d = {"format": self.format, "path": str(self.path), "cameras": list(self.camera_names),
             "rate_hz": self.options.rate_hz, "image_storage": self.options.image_storage}
        if self.options.image_storage == "jpeg":
            d["jpeg_quality"] = self.options.jpeg_quality
        if self.layout.invalid_clips:
            d["invalid_clips_left_out"] = len(self.layout.invalid_clips)
        return d

    def unit_report(self, unit: Unit) -> dict | None:
        c = self._counts.get(unit.id)
        return None if c is None else dict(sorted(c.items()))

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_counts"] = {}
        return d

    # ---------------------------------------------------------------------------------------- a clip
    def _open_camera(self, clip: str, chunk: int, name: str, cal: CameraCalibration) -> _Camera:
        zpath = self.layout.chunk_file(name, chunk)
        if not zpath.exists():
            raise MissingFeature(f"clip {clip} has no {name} video: the chunk zip is missing", zpath)
        zf = ChunkZip(zpath, f"{name} chunk zip")
        try:
            ts_member = self.layout.member(name, "frame_timestamps", clip)
            video_member = self.layout.member(name, "video", clip)
            for m, what in ((video_member, "video"), (ts_member, "frame timestamps")):
                if not zf.has(m):
                    raise MissingFeature(f"clip {clip} has no {name} {what} (no member {m})", zf.path)
            t = zf.table(ts_member, ["timestamp"])
            col = t.column("timestamp")
            where_ts = zf.where(ts_member)
            if col.null_count or not str(col.type).startswith(("int", "uint")):
                raise TritoolError(f"timestamp must be integer microseconds without nulls (is {col.type}, "
                                   f"{col.null_count} null)", where_ts)
            ts = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.int64)
            if len(ts) == 0:
                raise TritoolError("no frame timestamps", where_ts)
            if np.any(np.diff(ts) <= 0):
                i = int(np.flatnonzero(np.diff(ts) <= 0)[0])
                raise TritoolError(f"timestamps do not increase at row {i + 1} ({ts[i]} then {ts[i + 1]})", where_ts)
            where_v = zf.where(video_member)
            video = VideoFrames(zf.open(video_member), where_v, max_pixels=self.max_image_pixels,
                                max_frames=len(ts) + 1, threads=self.options.decode_threads)
            try:
                if len(video) != len(ts):
                    raise TritoolError(f"video has {len(video)} frames, its timestamps {len(ts)} ({ts_member})",
                                       where_v)
                if (video.width, video.height) != (cal.width, cal.height):
                    raise TritoolError(f"video is {video.width}x{video.height}, the intrinsics say "
                                       f"{cal.width}x{cal.height}", where_v)
            except BaseException:
                video.close()
                raise
        except BaseException:
            zf.close()
            raise
        return _Camera(name, cal, ts, video, zf, video_member)

    def _clip_tables(self, clip: str, chunk: int):
        ipath = self.layout.chunk_file("camera_intrinsics", chunk)
        epath = self.layout.chunk_file("sensor_extrinsics", chunk)
        intr = read_table(ipath, "camera intrinsics", ["clip_id", "camera_name", *INTRINSICS_COLUMNS])
        extr = read_table(epath, "sensor extrinsics", ["clip_id", "sensor_name", *EXTRINSICS_COLUMNS])
        cals = camera_calibrations(intr, extr, clip, self.camera_names, str(ipath), str(epath))
        ego_zip = self.layout.chunk_file("egomotion", chunk)
        with ChunkZip(ego_zip, "egomotion chunk zip") as zf:
            member = self.layout.member("egomotion", "egomotion", clip)
            if not zf.has(member):
                raise TritoolError(f"clip {clip} has no egomotion (no member {member})", zf.path)
            ego = Egomotion(zf.table(member, EGOMOTION_COLUMNS), zf.where(member))
        return cals, ego

    def frames(self, unit: Unit) -> Iterator[Frame | BadRecord]:
        clip, chunk = unit.id, int(unit.info["chunk"])
        counts = self._counts.setdefault(clip, Counter())
        cals, ego = self._clip_tables(clip, chunk)
        bad = {c: why for c, why in cals.items() if isinstance(why, str)}
        if bad:  # the clip cannot give frames of the whole rig: one record for the clip
            cam, why = next(iter(bad.items()))
            yield BadRecord(f"clip {clip}", why)
            return
        cams: list[_Camera] = []
        try:
            for name in self.camera_names:
                try:
                    cams.append(self._open_camera(clip, chunk, name, cals[name]))
                except MissingFeature as e:  # a camera missing from the clip: a bad record for the clip
                    yield BadRecord(e.where or f"clip {clip}", e.message)
                    return
            yield from self._clip_frames(clip, cams, ego, counts)
        finally:
            for c in cams:
                c.close()

    def _clip_frames(self, clip: str, cams: list[_Camera], ego: Egomotion, counts: Counter) -> Iterator:
        o = self.options
        first = max(int(c.ts_us[0]) for c in cams)
        last = min(int(c.ts_us[-1]) for c in cams)
        times = frame_times(first, last, o.rate_hz)
        if not len(times):
            yield BadRecord(f"clip {clip}", f"the cameras' frames do not overlap in time (latest start {first} us, "
                                            f"earliest end {last} us)")
            return
        tol = o.sync_tolerance_ms * 1000.0
        picks = np.stack([nearest_frames(c.ts_us, times, tol) for c in cams])  # (cameras, frames)
        complete = (picks >= 0).all(axis=0)  # only these frames' images are decoded
        streams = [_FrameStream(c, sorted(set(row[complete].tolist()))) for c, row in zip(cams, picks)]
        storage = "raw:rgb8" if o.image_storage == "raw" else "jpeg"

        def encode(frame) -> bytes:  # an av.VideoFrame: RGB conversion and JPEG encode off the decoding thread
            img = frame.to_ndarray(format="rgb24")
            return img.tobytes() if storage == "raw:rgb8" else encode_jpeg(img, o.jpeg_quality)

        pool = ThreadPoolExecutor(max_workers=o.encode_threads) if o.encode_threads > 0 else None
        pending: deque = deque()
        try:
            for k, t in enumerate(times.tolist()):
                if not complete[k]:
                    missing = [c.name for c, i in zip(cams, picks[:, k]) if i < 0]
                    counts["frames_without_all_cameras"] += 1
                    pending.append(BadRecord(f"clip {clip} t={t} us", f"camera(s) {missing} have no frame within "
                                                                      f"{o.sync_tolerance_ms:g} ms"))
                else:
                    images = [s.get(int(i)) for s, i in zip(streams, picks[:, k])]
                    jobs = [pool.submit(encode, img) if pool else _Done(encode(img)) for img in images]
                    pending.append((k, t, [int(i) for i in picks[:, k]], jobs))
                while len(pending) > ENCODE_AHEAD:
                    yield self._finish(clip, cams, ego, pending.popleft(), storage, counts)
            while pending:
                yield self._finish(clip, cams, ego, pending.popleft(), storage, counts)
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)

    def _finish(self, clip: str, cams: list[_Camera], ego: Egomotion, item, storage: str, counts: Counter):
        if isinstance(item, BadRecord):
            return item
        k, t, idx, jobs = item
        try:
            T_world_ego = ego.at(t)
            cam_poses = [ego.at(int(c.ts_us[i])) for c, i in zip(cams, idx)]
        except TritoolError as e:
            counts["frames_without_ego_pose"] += 1
            return BadRecord(f"clip {clip} t={t} us", e.one_line())
        images = []
        for c, i, job, T in zip(cams, idx, jobs, cam_poses):
            cal = c.cal
            extra = {"physical_ai_av": {
                "clip_id": clip, "camera": c.name, "video_frame": i, "video_pts": int(c.video.frame_pts[i]),
                "stored_as": ("JPEG re-encode of the decoded video frame" if storage == "jpeg"
                              else "raw RGB of the decoded video frame"),
                **({"jpeg_quality": self.options.jpeg_quality} if storage == "jpeg" else {}),
                "ftheta_cx_cy": [cal.cx, cal.cy], "pixel_centre_shift": PIXEL_CENTRE_SHIFT}}
            images.append(CameraImage(
                name=c.name, timestamp_ns=int(c.ts_us[i]) * 1000, image_bytes=job.result(), image_format=storage,
                width=cal.width, height=cal.height, K=cal.K.copy(), T_ego_cam=cal.T_rig_cam.copy(),
                distortion_model="ftheta", distortion=cal.distortion.copy(), T_world_ego=T,
                extra_json=json.dumps(extra, sort_keys=True), source_ref=f"{c.zip.where(c.member)} frame {i}"))
        counts["frames"] += 1
        return Frame(scene=clip, frame_index=k, timestamp_ns=int(t) * 1000, T_world_ego=T_world_ego, cameras=images,
                     source_ref=f"clip {clip} t={t} us")


class _Done:
    """A finished result in a Future's shape (no encode threads)."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value


class _FrameStream:
    """One camera's decoded frames at ascending indices, each decoded once (a frame two frame times share
    is handed out twice)."""

    def __init__(self, cam: _Camera, indices: list[int]):
        self._it = cam.video.frames(indices, format=None)
        self._last = None

    def get(self, index: int):
        """The av.VideoFrame of frame `index` (ascending calls; the same index again is the same frame)."""
        while self._last is None or self._last[0] < index:
            self._last = next(self._it)
        if self._last[0] != index:
            raise AssertionError(f"frame {index} requested after {self._last[0]}")
        return self._last[1]
