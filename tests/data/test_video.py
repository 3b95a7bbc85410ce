"""Video frames by number (data/video.py): a frame-numbered synthetic H.264 MP4 written with PyAV; seeking
returns the frame at the asked timestamp, decodes from the nearest keyframe (not the start), and bad files
are one line naming the file."""

import numpy as np
import pytest

from tritool.data.video import VideoFrames, write_mp4
from tritool.errors import TritoolError

H, W = 48, 64
STEP_US = 33_333  # 30 fps


def numbered(k: int) -> np.ndarray:
    """Frame k shows k's 8 bits as a 2x4 grid of 24x16 white (1) / black (0) blocks, robust to lossy coding."""
    img = np.zeros((H, W, 3), np.uint8)
    for b in range(8):
        if (k >> b) & 1:
            r, c = divmod(b, 4)
            img[24 * r:24 * r + 24, 16 * c:16 * c + 16] = 255
    return img


def number_of(img: np.ndarray) -> int:
    return sum(1 << b for b in range(8) if img[24 * (b // 4) + 12, 16 * (b % 4) + 8].mean() > 127)


def write_numbered(path, n=40, gop=8, bframes=0, crf=0):
    write_mp4(path, (numbered(k) for k in range(n)), [k * STEP_US for k in range(n)], gop=gop, bframes=bframes, crf=crf)
    return path


def test_frames_are_numbered_by_presentation_time(tmp_path):
    with VideoFrames(write_numbered(tmp_path / "v.mp4")) as v:
        assert len(v) == 40 and (v.width, v.height) == (W, H)
        np.testing.assert_array_equal(v.frame_pts, np.arange(40) * STEP_US)  # 1/1e6 time base: ticks are us
        assert v.seconds(7) == pytest.approx(7 * STEP_US * 1e-6, abs=1e-12)
        np.testing.assert_array_equal(np.flatnonzero(v.keyframe), [0, 8, 16, 24, 32])
        assert v.decoded == 0  # opening demuxes only


def test_seeking_returns_the_frame_at_the_asked_timestamp_and_skips_gaps(tmp_path):
    """Frames 0, 5, 17, 30, 39 with a keyframe every 8: 0..5 in one run (6 decodes), then a seek to keyframe 16
    (16, 17), to 24 (24..30), to 32 (32..39): 23 decodes of 40, and every image shows its own number."""
    want = [0, 5, 17, 30, 39]
    with VideoFrames(write_numbered(tmp_path / "v.mp4")) as v:
        got = [(i, number_of(img)) for i, img in v.frames(want)]
        assert got == [(i, i) for i in want]
        assert v.decoded == 6 + 2 + 7 + 8


def test_b_frames_decode_in_presentation_order(tmp_path):
    """With B-frames the packets arrive out of presentation order; frames are still numbered by time."""
    with VideoFrames(write_numbered(tmp_path / "b.mp4", n=30, gop=10, bframes=2, crf=20)) as v:
        np.testing.assert_array_equal(v.frame_pts, np.arange(30) * STEP_US)
        assert [number_of(img) for _, img in v.frames(range(30))] == list(range(30))
    with VideoFrames(tmp_path / "b.mp4") as v:
        assert [(i, number_of(img)) for i, img in v.frames([3, 14, 29])] == [(3, 3), (14, 14), (29, 29)]


def test_out_of_range_and_unordered_requests(tmp_path):
    with VideoFrames(write_numbered(tmp_path / "v.mp4", n=10)) as v:
        with pytest.raises(TritoolError, match="frame 10 requested, the video has 10"):
            list(v.frames([10]))
        with pytest.raises(ValueError, match="ascending"):
            list(v.frames([3, 2]))


def test_garbage_and_truncated_files_are_one_line(tmp_path):
    bad = tmp_path / "garbage.mp4"
    bad.write_bytes(b"\x00not a video" * 100)
    with pytest.raises(TritoolError, match="cannot open video") as e:
        VideoFrames(bad)
    assert str(bad) in e.value.one_line() and "\n" not in e.value.one_line()
    data = write_numbered(tmp_path / "v.mp4", n=40).read_bytes()
    cut = tmp_path / "cut.mp4"
    for tenths in (3, 6, 9):  # moov at the front: the index survives, the packets at the cut are corrupt
        cut.write_bytes(data[: len(data) * tenths // 10])
        with pytest.raises(TritoolError, match=r"video packet \d+ is corrupt \(truncated file\?\)") as e:
            VideoFrames(cut)
        assert str(cut) in e.value.one_line() and "\n" not in e.value.one_line()


def test_size_limit_applies_before_decoding(tmp_path):
    path = write_numbered(tmp_path / "v.mp4", n=4)
    with pytest.raises(TritoolError, match=r"video stream is 64x48 \(0 MP\), over the limit of 0.001 MP"):
        VideoFrames(path, max_pixels=1000)
    with pytest.raises(TritoolError, match="more than 3 frames"):
        VideoFrames(path, max_frames=3)
