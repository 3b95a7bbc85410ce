"""Decompression bombs (issue 15 item 6, images): a JPEG/PNG whose header claims more than max_pixels is
refused with one line naming the file and the limit, before anything of that size is allocated, in
check_encoded, decode_rgb, decode_depth and so in the decode path of fit, eval-recon and export-tokens;
OpenCV's own size limit never surfaces as cv2.error."""

import re
import subprocess
import sys
import textwrap
import zlib

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tests.engine_fixtures import train_tiny
from tritool.cli.app import app
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS, check_encoded, decode_depth, decode_rgb, encode_jpeg, encode_png
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.errors import TritoolError

runner = CliRunner()


def jpeg_claiming(side: int) -> bytes:
    """A ~10 KB baseline JPEG (128x128 of smooth noise) whose SOF0 header claims side x side."""
    rng = np.random.default_rng(0)
    img = cv2.resize(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), (128, 128), interpolation=cv2.INTER_CUBIC)
    data = bytearray(encode_jpeg(img, 90))
    i = data.find(b"\xff\xc0")  # SOF0: marker, length (2), precision (1), height (2), width (2)
    data[i + 5:i + 9] = side.to_bytes(2, "big") * 2
    return bytes(data)


def png_claiming(w: int, h: int) -> bytes:
    """A tiny 16-bit PNG whose IHDR claims w x h (with a valid chunk CRC, so Pillow reads the header)."""
    data = bytearray(encode_png(np.zeros((4, 4), np.uint16)))
    assert data[12:16] == b"IHDR"
    data[16:24] = w.to_bytes(4, "big") + h.to_bytes(4, "big")
    data[29:33] = zlib.crc32(bytes(data[12:29])).to_bytes(4, "big")
    return bytes(data)


def test_bombs_are_what_they_claim():
    import simplejpeg

    assert 4_000 < len(jpeg_claiming(30000)) < 16_000
    assert simplejpeg.decode_jpeg_header(jpeg_claiming(30000))[:2] == (30000, 30000)
    assert check_encoded(jpeg_claiming(30000), "jpeg", "x", max_pixels=None) == (30000, 30000)  # no limit: accepted
    assert check_encoded(png_claiming(20000, 20000), "png", "x", max_pixels=10**9) == (20000, 20000)


@pytest.mark.parametrize("side", [30000, 60000])
def test_jpeg_bombs_are_refused_in_one_line_before_any_decode(side, monkeypatch):
    import simplejpeg

    def never(*a, **k):
        raise AssertionError("decoded a bomb")

    monkeypatch.setattr(simplejpeg, "decode_jpeg", never)
    monkeypatch.setattr(cv2, "imdecode", never)
    msg = (f"cam/x.jpg: image is {side}x{side} ({side * side // 10**6} MP), over the limit of 64 MP "
           "(--max-image-pixels raises it)")
    for call in (lambda: check_encoded(jpeg_claiming(side), "jpeg", "cam/x.jpg"),
                 lambda: decode_rgb(jpeg_claiming(side), "jpeg", "cam/x.jpg")):
        with pytest.raises(TritoolError) as e:
            call()
        assert str(e.value) == msg
    assert DEFAULT_MAX_IMAGE_PIXELS == 64_000_000


def test_png_bomb_is_refused_for_images_and_depth():
    bomb = png_claiming(20000, 20000)
    for call in (lambda: check_encoded(bomb, "png", "d.png"), lambda: decode_rgb(bomb, "png", "d.png"),
                 lambda: decode_depth(bomb, 0.01, "d.png")):
        with pytest.raises(TritoolError, match=r"^d\.png: image is 20000x20000 \(400 MP\), over the limit of 64 MP"):
            call()
    with pytest.raises(TritoolError, match=r"over the limit of 1\.5e-05 MP"):  # the keyword sets it
        decode_depth(encode_png(np.zeros((4, 4), np.uint16)), 0.01, "d.png", max_pixels=15)
    assert decode_depth(encode_png(np.zeros((4, 4), np.uint16)), 0.01, "d.png", max_pixels=16).shape == (4, 4)


def test_beyond_opencvs_own_limit_is_a_tritool_error_not_cv2_error(monkeypatch):
    """With the limit raised past OpenCV's (2^30 pixels) and libjpeg-turbo's path refusing, OpenCV's
    refusal (before it allocates) is one line, never a cv2.error traceback."""
    import simplejpeg

    def refuse(*a, **k):
        raise ValueError("refused")

    monkeypatch.setattr(simplejpeg, "decode_jpeg", refuse)
    with pytest.raises(TritoolError, match=r"^x\.jpg: cannot decode jpeg image \(OpenCV: .*CV_IO_MAX_IMAGE_PIXELS"):
        decode_rgb(jpeg_claiming(60000), "jpeg", "x.jpg", max_pixels=None)


def test_refusing_a_bomb_allocates_nothing_big(repo_root):
    """Peak RSS of a fresh process that is handed the bombs grows by well under the 2.7 GB a 30000x30000
    decode would take (measured on the old code: +5.1 GB for the JPEG)."""
    code = textwrap.dedent(f"""
        import resource, sys
        sys.path.insert(0, {str(repo_root)!r})
        from tests.security.test_image_limits import jpeg_claiming, png_claiming
        from tritool.data.images import decode_depth, decode_rgb
        from tritool.errors import TritoolError
        bombs = [(decode_rgb, jpeg_claiming(30000), "jpeg"), (decode_rgb, jpeg_claiming(60000), "jpeg"),
                 (decode_rgb, png_claiming(20000, 20000), "png")]
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        refused = 0
        for fn, data, fmt in bombs:
            try:
                fn(data, fmt, "x")
            except TritoolError:
                refused += 1
        try:
            decode_depth(png_claiming(20000, 20000), 0.01, "d")
        except TritoolError:
            refused += 1
        print(refused, (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    refused, grew_mb = map(int, p.stdout.split())
    assert refused == 4 and grew_mb < 50


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    shards = tmp_path_factory.mktemp("shards")
    ingest(FakeSource(scenes=("a", "b"), n=2), shards, IngestOptions(val_scenes=["b"], command="t"))
    return shards, train_tiny(shards, tmp_path_factory.mktemp("run") / "r", steps=2)


def test_fit_eval_and_export_check_the_limit_and_can_raise_it(trained, tmp_path):
    """Shards are untrusted: the decode path of every verb checks the header (16x24 = 384 pixels here, so
    a limit of 100 refuses them), and --max-image-pixels sets the limit."""
    shards, run = trained
    calls = {
        "fit": ["fit", "--data", str(shards), "--out", str(tmp_path / "f"), "--steps", "1", "--workers", "0"],
        "eval-recon": ["eval-recon", str(run), "--data", str(shards), "--out", str(tmp_path / "e"), "--workers", "0"],
        "export-tokens": ["export-tokens", str(run), "--data", str(shards), "--out", str(tmp_path / "t"),
                          "--patch", "4,4,4", "--loader-workers", "0"],
    }
    for verb, args in calls.items():
        res = runner.invoke(app, [*args, "--max-image-pixels", "100"])
        assert res.exit_code == 2, (verb, res.output)
        lines = [l for l in res.output.splitlines() if l.strip()]
        assert lines[-1].startswith("error: ") and "image is 24x16 (0 MP), over the limit of 0.0001 MP" in lines[-1], (verb, res.output)
        # and names the shard, row and camera (issue 22 item 14: eval-recon's mean-colour pass did not)
        assert re.match(rf"error: {re.escape(str(shards))}/\S+\.arrow#row\d+ CAM_\w+: ", lines[-1]), (verb, lines[-1])
    res = runner.invoke(app, [*calls["eval-recon"], "--max-image-pixels", "384"])
    assert res.exit_code == 0, res.output
