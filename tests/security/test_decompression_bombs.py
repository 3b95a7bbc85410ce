"""Headers and chunk records cannot make ingest allocate what they claim (issue 15 item 6).

Before: an MCAP chunk of a few kB that really decompresses to 512 MB (2 GiB in the issue) was decompressed
(RSS = its size), a zstd/lz4 stream whose own size claim is larger than its record's allocated that much,
a JPEG header claiming 30000x30000 (calibration agreeing) was accepted, and depth PNGs were not checked."""

import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.data.fixtures import FakeSource
from tritool.cli.app import app
from tritool.data.images import encode_jpeg
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.errors import TritoolError
from tritool.geometry import camera

runner = CliRunner()
MiB = 1 << 20
BOMB = 512 * MiB  # decompressed; the default limit is 256 MB


def _zstd_zeros(n: int, content_size: bool = True) -> bytes:
    """zstd frame of n bytes: an unknown-opcode record spanning the chunk (records parse in one step)."""
    import zstandard

    co = zstandard.ZstdCompressor(level=1, write_content_size=content_size).compressobj(size=n if content_size else -1)
    parts = [co.compress(struct.pack("<BQ", 0x80, n - 9))]
    left = n - 9
    zero = bytes(MiB)
    while left:
        k = min(left, MiB)
        parts.append(co.compress(zero[:k]))
        left -= k
    parts.append(co.flush())
    return b"".join(parts)


def _lz4_zeros(n: int, store_size: bool) -> bytes:
    import lz4.frame

    c = lz4.frame.LZ4FrameCompressor()
    parts = [c.begin(n if store_size else 0), c.compress(struct.pack("<BQ", 0x80, n - 9))]
    zero = bytes(MiB)
    left = n - 9
    while left:
        k = min(left, MiB)
        parts.append(c.compress(zero[:k]))
        left -= k
    parts.append(c.flush())
    return b"".join(parts)


def write_bomb_mcap(path: Path, sample: Path, chunk_data: bytes, uncompressed_size: int, summary: bool = True):
    """An MCAP with the sample log's schemas and channels and one chunk record holding `chunk_data` (zstd)."""
    from mcap.data_stream import RecordBuilder
    from mcap.reader import make_reader
    from mcap.records import Chunk, ChunkIndex, DataEnd, Footer, Header

    with open(sample, "rb") as f:
        s = make_reader(f).get_summary()
    b = RecordBuilder()
    Header(profile="", library="bomb").write(b)
    for sch in s.schemas.values():
        sch.write(b)
    for ch in s.channels.values():
        ch.write(b)
    start = 8 + b.count
    Chunk(compression="zstd", data=chunk_data, message_start_time=0, message_end_time=1,
          uncompressed_crc=0, uncompressed_size=uncompressed_size).write(b)
    length = 8 + b.count - start
    DataEnd(data_section_crc=0).write(b)
    if summary:
        summary_start = 8 + b.count
        for sch in s.schemas.values():
            sch.write(b)
        for ch in s.channels.values():
            ch.write(b)
        ChunkIndex(message_start_time=0, message_end_time=1, chunk_start_offset=start, chunk_length=length,
                   message_index_offsets={}, message_index_length=0, compression="zstd",
                   compressed_size=len(chunk_data), uncompressed_size=uncompressed_size).write(b)
        Footer(summary_start=summary_start, summary_offset_start=0, summary_crc=0).write(b)
    magic = b"\x89MCAP0\r\n"
    path.write_bytes(magic + b.end() + (magic if summary else b""))


PEAK = r"""
import atexit, runpy, sys
def peak():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            print("PEAK_KB", line.split()[1], file=sys.stderr)
atexit.register(peak)
sys.argv = ["tritool", *sys.argv[1:]]
runpy.run_module("tritool", run_name="__main__")
"""


def _run_with_peak(args, cwd) -> tuple[int, str, int]:
    res = subprocess.run([sys.executable, "-c", PEAK, *args], capture_output=True, text=True, timeout=300,
                         cwd=cwd, env={**os.environ, "COLUMNS": "300"})
    peak = [int(l.split()[1]) for l in res.stderr.splitlines() if l.startswith("PEAK_KB")]
    return res.returncode, res.stdout + res.stderr, peak[0] // 1024 if peak else -1


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="peak RSS from /proc (Linux)")
@pytest.mark.parametrize("summary", [True, False], ids=["indexed", "linear"])
def test_mcap_chunk_bomb_is_refused_with_bounded_memory(repo_root, tmp_path, summary):
    data = _zstd_zeros(BOMB)
    assert len(data) < 64 * 1024  # a few kB on disk
    bomb = tmp_path / "bomb.mcap"
    write_bomb_mcap(bomb, repo_root / "sample_data" / "mcap" / "synth-0000.mcap", data, BOMB, summary=summary)
    code, output, peak_mb = _run_with_peak(["ingest", str(bomb), "--out", str(tmp_path / "out")], repo_root)
    assert code == 2, output
    errors = [l for l in output.splitlines() if l.startswith("error:")]
    assert len(errors) == 1 and str(bomb) in errors[0], output
    assert "512.0 MB decompressed, over the limit of 256 MB (--max-chunk-mb raises it)" in errors[0]
    assert "MCAP chunk over the size limit" in errors[0] and "corrupt" not in errors[0]  # not called damage
    assert 0 < peak_mb < 400, peak_mb  # imports ~110 MB; decompressing would have taken > 512 MB
    assert not (tmp_path / "out").exists()


CHILD = r"""
import sys
from mcap.exceptions import McapError
from mcap.records import Chunk
from tritool.data.sources.mcap.read import decompress_chunk
errors = []
for name in sys.argv[1:]:
    compression, data = name.split(".")[-1], open(name, "rb").read()
    try:
        decompress_chunk(Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0,
                               uncompressed_crc=0, uncompressed_size=1 << 20))
        errors.append("none")
    except McapError as e:
        errors.append(type(e).__name__ + ": " + str(e))
for line in open("/proc/self/status"):
    if line.startswith("VmHWM:"):
        print(int(line.split()[1]) // 1024)
print("\n".join(errors))
"""


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="peak RSS from /proc (Linux)")
def test_lying_compressed_streams_never_allocate_their_claim(repo_root, tmp_path):
    """The chunk record says 1 MiB; the data decompresses to 512 MiB (zstd with and without a frame size,
    lz4 with and without a content size). Each is refused after at most ~1 MiB of output."""
    files = []
    for name, data in [("fcs.zstd", _zstd_zeros(BOMB)), ("nofcs.zstd", _zstd_zeros(BOMB, content_size=False)),
                       ("size.lz4", _lz4_zeros(BOMB, True)), ("nosize.lz4", _lz4_zeros(BOMB, False))]:
        (tmp_path / name).write_bytes(data)
        files.append(str(tmp_path / name))
    res = subprocess.run([sys.executable, "-c", CHILD, *files], capture_output=True, text=True, timeout=300,
                         cwd=repo_root, env={**os.environ, "PYTHONPATH": str(repo_root)})
    assert res.returncode == 0, res.stderr
    peak, *errors = res.stdout.splitlines()
    assert len(errors) == 4 and all(e.startswith("McapError") for e in errors), errors
    assert "zstd frame claims 536870912 bytes, its record says 1048576" in errors[0]
    assert "does not end at the 1048576 bytes" in errors[2] and "does not end at the 1048576 bytes" in errors[3]
    assert int(peak) < 120, peak  # interpreter + mcap + codecs ~40 MB; any 512 MB allocation shows


def test_max_chunk_mb_is_an_ingest_option(repo_root, tmp_path):
    log = repo_root / "sample_data" / "mcap" / "synth-0000.mcap"  # one chunk of 0.57 MB decompressed
    res = runner.invoke(app, ["ingest", str(log), "--out", str(tmp_path / "a"), "--max-chunk-mb", "0.5"])
    assert res.exit_code == 2 and "0.6 MB decompressed, over the limit of 0.5 MB" in res.output, res.output
    res = runner.invoke(app, ["ingest", str(log), "--out", str(tmp_path / "b"), "--max-chunk-mb", "1"])
    assert res.exit_code == 0, res.output


def test_chunks_overlapping_in_time_count_together(tmp_path):
    """The log-time merge holds every chunk whose time range is open: their sum is bounded too."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from tritool.data.sources.mcap.read import ChunkTooLarge, iter_indexed

    path = tmp_path / "overlap.mcap"
    rng = np.random.default_rng(0)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=300_000, compression=CompressionType.NONE)
        w.start()
        sid = w.register_schema("raw", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        # two chunks of ~300 kB, each spanning t = 0..9 s: both are open at once during the merge
        for t in [*range(0, 10, 2), *range(1, 10, 2)]:
            w.add_message(cid, log_time=t * 10**9, publish_time=t * 10**9, data=rng.bytes(60_000))
        w.finish()
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
        sizes = [ci.uncompressed_size for ci in s.chunk_indexes]
        assert len(sizes) == 2
        times = [m.log_time for _, _, m in iter_indexed(f, s, max_chunk_bytes=sum(sizes))]
        assert times == [t * 10**9 for t in range(10)]
        with pytest.raises(ChunkTooLarge, match="chunks overlapping in time .* over the limit"):
            list(iter_indexed(f, s, max_chunk_bytes=max(sizes) + 1000))


class _BigImages(FakeSource):
    """FakeSource whose camera 0 carries `image` (and optionally depth) with a calibration that agrees."""

    def __init__(self, image: bytes = b"", size=(16, 24), depth: bytes | None = None, **kw):
        super().__init__(scenes=("a",), n=1, **kw)
        self.image, self.size, self.depth = image, size, depth

    def frames(self, unit):
        for f in super().frames(unit):
            c = f.cameras[0]
            h, w = self.size
            if self.image:
                c.image_bytes, c.width, c.height = self.image, w, h
                c.K = camera.make_K(20.0, 20.0, (w - 1) / 2, (h - 1) / 2)
            c.depth_bytes, c.depth_scale = self.depth, 0.001
            yield f


def _jpeg_claiming(w: int, h: int) -> bytes:
    """A real 24x16 JPEG whose SOF0 header says w x h (what a 10 kB bomb looks like to a header parser)."""
    data = bytearray(encode_jpeg(np.zeros((16, 24, 3), np.uint8)))
    sof = data.index(b"\xff\xc0")
    struct.pack_into(">HH", data, sof + 5, h, w)
    return bytes(data)


def _png_header(w: int, h: int) -> bytes:
    """Signature, IHDR (16-bit grey, w x h, valid CRC), a tiny IDAT and IEND: a header parser sees w x h."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))


def test_jpeg_header_over_the_pixel_limit_is_refused(tmp_path):
    bomb = _jpeg_claiming(30000, 30000)
    assert len(bomb) < 2000
    with pytest.raises(TritoolError, match=r"camera CAM_BACK: image is 30000x30000 \(900 MP\), over the limit of "
                                           r"64 MP \(--max-image-pixels raises it\)"):
        ingest(_BigImages(bomb, (30000, 30000)), tmp_path / "a", IngestOptions(command="t"))
    assert not (tmp_path / "a").exists()
    # under --skip-bad it is a skipped frame, listed with that reason
    with pytest.raises(TritoolError, match="no usable frames"):
        ingest(_BigImages(bomb, (30000, 30000)), tmp_path / "b", IngestOptions(command="t", skip_bad=True))


def test_max_image_pixels_is_an_ingest_option(repo_root, tmp_path):
    src = str(repo_root / "sample_data" / "nuscenes")  # 256x160 images: 40960 pixels
    res = runner.invoke(app, ["ingest", src, "--out", str(tmp_path / "a"), "--scenes", "synth-0000",
                              "--max-image-pixels", "40000"])
    assert res.exit_code == 2 and "image is 256x160 (0 MP), over the limit of 0.04 MP" in res.output, res.output
    res = runner.invoke(app, ["ingest", src, "--out", str(tmp_path / "b"), "--scenes", "synth-0000",
                              "--max-image-pixels", "40960"])
    assert res.exit_code == 0, res.output


def test_depth_png_headers_are_checked_at_ingest(tmp_path):
    with pytest.raises(TritoolError, match=r"camera CAM_BACK depth: .*20000x20000|camera CAM_BACK depth: corrupt png"):
        ingest(_BigImages(depth=_png_header(20000, 20000)), tmp_path / "a", IngestOptions(command="t"))
    with pytest.raises(TritoolError, match=r"camera CAM_BACK depth: image is 2000x2000, calibration says 24x16"):
        ingest(_BigImages(depth=_png_header(2000, 2000)), tmp_path / "b", IngestOptions(command="t"))
    with pytest.raises(TritoolError, match=r"camera CAM_BACK depth: image bytes are not png"):
        ingest(_BigImages(depth=b"\xff\xd8\xff not a png"), tmp_path / "c", IngestOptions(command="t"))
    # a depth PNG of the image's size passes (the sample data's depth labels: tests/data)
    m = ingest(_BigImages(depth=_png_header(24, 16)), tmp_path / "d", IngestOptions(command="t"))
    assert m["totals"]["frames"] == 1
