"""The cheap image check run at ingest on every image (check_encoded): sizes, and what it refuses."""

import numpy as np
import pytest

from tritool.data.images import check_encoded, encode_jpeg, encode_png
from tritool.errors import TritoolError


def _jpeg(w=24, h=16) -> bytes:
    return encode_jpeg(np.full((h, w, 3), 90, dtype=np.uint8))


def test_jpeg_and_png_sizes_and_a_size_mismatch():
    assert check_encoded(_jpeg(), "jpeg", "cam") == (24, 16)
    assert check_encoded(encode_png(np.zeros((5, 7, 3), np.uint8)), "png", "cam", 7, 5) == (7, 5)
    with pytest.raises(TritoolError, match="image is 24x16, calibration says 20x16"):
        check_encoded(_jpeg(), "jpeg", "cam", 20, 16)


def test_pillow_decides_when_libjpeg_turbo_refuses_a_header(monkeypatch):
    """simplejpeg (libjpeg-turbo) is only the fast path: headers it cannot read (it refuses some unusual
    subsamplings) go to Pillow, which accepts a valid image and words the error for a corrupt one."""
    import simplejpeg

    def refuse(data):
        raise ValueError("tjDecompressHeader3(): Could not determine subsampling level of JPEG image")

    monkeypatch.setattr(simplejpeg, "decode_jpeg_header", refuse)
    assert check_encoded(_jpeg(30, 10), "jpeg", "cam", 30, 10) == (30, 10)
    monkeypatch.undo()
    garbage = b"\xff\xd8\xff" + bytes(200) + b"\xff\xd9"  # JPEG magic and end marker, no header
    with pytest.raises(TritoolError, match=r"^cam: corrupt jpeg header \("):
        check_encoded(garbage, "jpeg", "cam")


def test_truncated_and_mislabelled_images():
    with pytest.raises(TritoolError, match="truncated"):
        check_encoded(_jpeg()[:-40], "jpeg", "cam")
    # zero padding after the end-of-image marker (some encoders pad to a block size) is accepted
    assert check_encoded(_jpeg() + bytes(64), "jpeg", "cam") == (24, 16)
    assert check_encoded(memoryview(_jpeg()), "jpeg", "cam") == (24, 16)
    with pytest.raises(TritoolError, match="truncated"):
        check_encoded(_jpeg()[:-40] + bytes(64), "jpeg", "cam")
    with pytest.raises(TritoolError, match="not png"):
        check_encoded(_jpeg(), "png", "cam")
    with pytest.raises(TritoolError, match="empty image"):
        check_encoded(b"", "jpeg", "cam")
