"""Video frames through PyAV (FFmpeg's demuxers and decoders; never a hand-written codec).

Reading (`VideoFrames`): a video's frames are numbered in presentation order, 0, 1, ... (the PhysicalAI-AV
devkit's convention: frame i of a camera's MP4 is row i of its timestamps table, `physical_ai_av/video.py`).
Opening demuxes the stream once without decoding (`frame_pts`, the presentation timestamps in stream
ticks, and which frames are keyframes); `frames(indices)` then decodes forward through the requested
frames one at a time, and seeks (`container.seek` to the keyframe at or before the next requested frame,
in the stream's time base) whenever a keyframe lies between the decoder's position and that frame, so a
sparse request decodes from the nearest keyframe instead of from the start, and nothing but the current
frame is held. A request is matched by pts, never by counting frames after a seek.

Untrusted files: the stream's size is checked against `max_pixels` before the first decode and every
decoded frame against it again (a stream may change size mid-way); the frame count is bounded
(`max_frames`) while demuxing; FFmpeg's errors (garbage, truncated files: `av.error.InvalidDataError`) and a
file that ends before its requested frames become one-line `TritoolError`s naming the file.

Writing (`write_mp4`): H.264 (libx264, inside PyAV's wheel) in an MP4, for the synthetic fixtures and
benchmarks. Verified write/seek behaviour: notes/i24-research.md c.2, c.3
(PyAV 18.1.1; `seek(offset, stream=s)` takes `offset` in that stream's time base).
"""

from __future__ import annotations

import fractions
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator

import numpy as np

from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.errors import TritoolError

# A 20 s PhysicalAI-AV clip at 30 fps has ~600 frames; an hour at 60 fps 216,000. Beyond this a container is
# refused while demuxing (its index alone would be the allocation a hostile file asks for).
DEFAULT_MAX_FRAMES = 1_000_000
MICROSECONDS = fractions.Fraction(1, 1_000_000)


def _ffmpeg_error(e: Exception) -> str:
    text = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
    return text[:200]


class VideoFrames:
    """The first video stream of a container (a path or a seekable binary file), frames by number.

    Attributes after opening: width, height (pixels), time_base (Fraction, seconds per pts tick),
    frame_pts (N,) int64 presentation timestamps in ascending order (frame i = frame_pts[i]),
    keyframe (N,) bool, decoded (frames decoded so far: a seek decodes fewer).
    `threads`: decoder threads (0: FFmpeg's choice, frame and slice threading).
    """

    def __init__(self, file: str | Path | BinaryIO, where: str = "", max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS,
                 max_frames: int = DEFAULT_MAX_FRAMES, threads: int = 0):
        import av

        self.where = where or str(file if isinstance(file, (str, Path)) else getattr(file, "name", file))
        self.max_pixels = max_pixels
        self.decoded = 0
        try:
            self._container = av.open(file if not isinstance(file, Path) else str(file), mode="r")
        except (av.error.FFmpegError, UnicodeDecodeError) as e:  # garbage, a truncated file without its index
            raise TritoolError(f"cannot open video ({_ffmpeg_error(e)})", self.where) from None
        try:
            if not self._container.streams.video:
                raise TritoolError("file has no video stream", self.where)
            self._stream = s = self._container.streams.video[0]
            self.width, self.height = int(s.codec_context.width), int(s.codec_context.height)
            self._check_size(self.width, self.height, "video stream")
            if s.time_base is None:
                raise TritoolError("video stream has no time base", self.where)
            self.time_base = fractions.Fraction(s.time_base)
            s.thread_type = "AUTO"
            s.thread_count = int(threads)
            self.frame_pts, self.keyframe = self._index(max_frames)
        except BaseException:
            self._container.close()
            raise
        self._index_of = {int(p): i for i, p in enumerate(self.frame_pts.tolist())}
        self._decoder: Iterator | None = None
        self._position = -1  # index of the last frame the decoder returned (-1: none since opening / seeking)

    def _check_size(self, w: int, h: int, what: str) -> None:
        if w <= 0 or h <= 0:
            raise TritoolError(f"{what} is {w}x{h}", self.where)
        if self.max_pixels is not None and w * h > self.max_pixels:
            raise TritoolError(f"{what} is {w}x{h} ({w * h / 1e6:.0f} MP), over the limit of "
                               f"{self.max_pixels / 1e6:g} MP (--max-image-pixels raises it)", self.where)

    def _index(self, max_frames: int) -> tuple[np.ndarray, np.ndarray]:
        """Presentation timestamps and keyframe flags of every packet, from the demuxer alone (no decode)."""
        import av

        pts, key = [], []
        try:
            for pkt in self._container.demux(self._stream):
                if pkt.size == 0 and pkt.pts is None:  # the flush packet at the end
                    continue
                if pkt.pts is None:
                    raise TritoolError(f"video packet {len(pts)} has no presentation timestamp", self.where)
                if pkt.is_corrupt:  # e.g. cut short by the end of a truncated file
                    raise TritoolError(f"video packet {len(pts)} is corrupt (truncated file?)", self.where)
                if len(pts) >= max_frames:
                    raise TritoolError(f"video has more than {max_frames:,} frames", self.where)
                pts.append(int(pkt.pts))
                key.append(bool(pkt.is_keyframe))
            self._container.seek(0, stream=self._stream) if pts else None
        except av.error.FFmpegError as e:
            raise TritoolError(f"corrupt video ({_ffmpeg_error(e)})", self.where) from None
        if not pts:
            raise TritoolError("video stream has no frames", self.where)
        order = np.argsort(np.asarray(pts, dtype=np.int64), kind="stable")
        frame_pts, keyframe = np.asarray(pts, dtype=np.int64)[order], np.asarray(key, dtype=bool)[order]
        if np.any(np.diff(frame_pts) <= 0):
            raise TritoolError("video has two frames with one presentation timestamp", self.where)
        if not keyframe[0]:
            raise TritoolError("video does not start with a keyframe", self.where)
        return frame_pts, keyframe

    def __len__(self) -> int:
        return len(self.frame_pts)

    def seconds(self, index: int) -> float:
        """Presentation time of frame `index` in seconds (stream ticks x time base)."""
        return float(self.frame_pts[index] * self.time_base)

    def _seek_to(self, index: int) -> None:
        """Seek to the keyframe at or before frame `index` (the demuxer's backward seek in stream ticks)."""
        self._container.seek(int(self.frame_pts[index]), stream=self._stream, backward=True, any_frame=False)
        self._decoder = None
        self._position = -1

    def _next_frame(self):
        import av

        if self._decoder is None:
            self._decoder = self._container.decode(self._stream)
        try:
            frame = next(self._decoder)
        except StopIteration:
            return None
        except av.error.FFmpegError as e:
            raise TritoolError(f"corrupt video ({_ffmpeg_error(e)})", self.where) from None
        self.decoded += 1
        self._check_size(frame.width, frame.height, f"decoded frame {self.decoded - 1}")
        return frame

    def frames(self, indices: Iterable[int], format: str | None = "rgb24") -> Iterator[tuple[int, np.ndarray]]:
        """(index, image (H, W, 3) uint8 in `format`, rgb24 or bgr24) for each of `indices` (ascending, no
        repeats), decoded forward, seeking past gaps that hold a keyframe (class docstring). format None:
        the decoded av.VideoFrame itself (its conversion can then run on another thread)."""
        keys = np.flatnonzero(self.keyframe)
        last = -1
        for want in indices:
            want = int(want)
            if not 0 <= want < len(self.frame_pts):
                raise TritoolError(f"frame {want} requested, the video has {len(self.frame_pts)}", self.where)
            if want <= last:
                raise ValueError(f"frames must be requested in ascending order ({want} after {last})")
            last = want
            key = int(keys[np.searchsorted(keys, want, side="right") - 1])  # keyframe at or before `want`
            if key > self._position:  # a keyframe lies ahead of the decoder: jump there instead of decoding up to it
                self._seek_to(want)
            while True:
                frame = self._next_frame()
                if frame is None:
                    raise TritoolError(f"video ends before frame {want} of {len(self.frame_pts)} (truncated?)",
                                       self.where)
                if frame.pts is None or int(frame.pts) not in self._index_of:
                    raise TritoolError(f"decoded frame has pts {frame.pts}, not one of the stream's packets",
                                       self.where)
                self._position = self._index_of[int(frame.pts)]
                if self._position >= want:
                    break
            if self._position != want:
                raise TritoolError(f"frame {want} did not decode (the decoder returned frame {self._position} "
                                   "in its place)", self.where)
            yield want, frame if format is None else frame.to_ndarray(format=format)

    def close(self) -> None:
        self._decoder = None
        self._container.close()

    def __enter__(self) -> "VideoFrames":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_mp4(path: str | Path, frames_rgb: Iterable[np.ndarray], pts: Iterable[int], fps: float = 30.0,
              crf: int = 18, gop: int = 30, bframes: int = 0, preset: str = "veryfast",
              time_base: fractions.Fraction = MICROSECONDS, bit_rate: int | None = None) -> None:
    """(H, W, 3) uint8 RGB frames (H, W even) -> H.264 yuv420p MP4 at `path`, frame k at pts[k] ticks of
    `time_base` (default microseconds), a keyframe every `gop` frames and only there, moov at the front
    (+faststart). Quality by `crf` (0 is lossless in luma; chroma still 4:2:0), or an average `bit_rate`
    (bits/s) instead when given."""
    import av

    pts_iter = iter(pts)
    with av.open(str(path), mode="w", options={"movflags": "+faststart"}) as out:
        stream = None
        for img in frames_rgb:
            img = np.ascontiguousarray(img, dtype=np.uint8)
            if stream is None:
                stream = out.add_stream("libx264", rate=fractions.Fraction(fps).limit_denominator(1001))
                stream.width, stream.height, stream.pix_fmt = img.shape[1], img.shape[0], "yuv420p"
                stream.time_base = stream.codec_context.time_base = time_base
                # scenecut=0: keyframes exactly every `gop` frames (x264 would add some at picture changes)
                stream.options = {"g": str(gop), "bf": str(bframes), "preset": preset, "x264-params": "scenecut=0",
                                  **({"crf": str(crf)} if bit_rate is None else {})}
                if bit_rate is not None:
                    stream.bit_rate = int(bit_rate)
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            frame.pts, frame.time_base = int(next(pts_iter)), time_base
            for pkt in stream.encode(frame):
                out.mux(pkt)
        if stream is None:
            raise ValueError("write_mp4: no frames")
        for pkt in stream.encode():
            out.mux(pkt)
