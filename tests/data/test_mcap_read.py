"""mcap/read.py iter_indexed against the mcap library's SeekingReader.iter_messages on the same files: same
messages, same order (log time, then chunk offset, then position), and its own checks of chunk framing."""

import io
import random
import struct

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import CRCValidationError
from mcap.writer import CompressionType, Writer

from tritool.data.sources.mcap.read import chunk_messages, crc32, iter_indexed


def _log(messages, compression=CompressionType.ZSTD, chunk_size=256, enable_crcs=True) -> bytes:
    """An MCAP file of (topic, log_time, payload) on JSON channels, chunks of ~chunk_size bytes."""
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=chunk_size, compression=compression, enable_crcs=enable_crcs)
    w.start()
    sid = w.register_schema("t.Msg", "jsonschema", b"{}")
    ids = {}
    for seq, (topic, t, payload) in enumerate(messages):
        if topic not in ids:
            ids[topic] = w.register_channel(topic, "json", sid)
        w.add_message(ids[topic], log_time=t, data=payload, publish_time=t + 1, sequence=seq)
    w.finish()
    return buf.getvalue()


def _read(data: bytes, topics, ours: bool):
    f = io.BytesIO(data)
    reader = make_reader(f, validate_crcs=True)
    if ours:
        it = iter_indexed(f, reader.get_summary(), topics)
    else:
        it = reader.iter_messages(topics=topics, log_time_order=True)
    return [(ch.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data), sch.name if sch else None)
            for sch, ch, m in it]


def _overlapping_messages():
    # Log times jump back and forth across chunk boundaries (chunks overlap in time), with ties inside a
    # chunk and between chunks.
    rng = random.Random(3)
    out = []
    for i in range(120):
        t = 1_000 + rng.choice([i, i // 4, 120 - i, 50])
        out.append((("/a", "/b", "/c")[i % 3], t, f'{{"i": {i}, "pad": "{"x" * rng.randint(0, 40)}"}}'.encode()))
    return out


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
@pytest.mark.parametrize("topics", [None, ["/a", "/c"], ["/b"], ["/nope"]])
def test_same_messages_same_order_as_the_library(compression, topics):
    data = _log(_overlapping_messages(), compression)
    ours, lib = _read(data, topics, True), _read(data, topics, False)
    assert len(make_reader(io.BytesIO(data)).get_summary().chunk_indexes) > 10
    assert ours == lib
    assert len(ours) == (120 if topics is None else sum(1 for i in range(120) if ("/a", "/b", "/c")[i % 3] in topics))
    assert [m[1] for m in ours] == sorted(m[1] for m in ours)


def test_in_order_log_is_read_in_file_order():
    msgs = [("/cam", 10 * i, bytes([i]) * (i + 1)) for i in range(40)]
    got = _read(_log(msgs), None, True)
    assert [(t, p) for _, t, _, _, p, _ in got] == [(t, p) for _, t, p in msgs]
    assert got[0][5] == "t.Msg"


def test_crc_mismatch_is_an_error():
    payload = b"0123456789" * 30
    data = bytearray(_log([("/a", 5, payload)], CompressionType.NONE, chunk_size=4096))
    at = bytes(data).index(payload) + 7
    data[at] ^= 0x20
    with pytest.raises(CRCValidationError):
        _read(bytes(data), None, True)


def test_crc32_is_zlibs():
    import zlib

    blob = random.Random(0).randbytes(100_000)
    assert crc32(blob) == zlib.crc32(blob) == crc32(memoryview(blob))
    assert crc32(b"123456789") == 0xCBF43926  # the CRC-32/IEEE check value


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def test_chunk_records_hand_made():
    msg = lambda cid, seq, t, data: _record(0x05, struct.pack("<HIQQ", cid, seq, t, t + 7) + data)
    chunk = msg(1, 9, 300, b"abc") + _record(0x04, b"channel record") + msg(2, 10, 100, b"") + msg(1, 11, 200, b"z")
    got = chunk_messages(chunk, None)
    assert [(t, i, m.channel_id, m.sequence, m.publish_time, bytes(m.data)) for t, i, m in got] == [
        (300, 0, 1, 9, 307, b"abc"), (100, 1, 2, 10, 107, b""), (200, 2, 1, 11, 207, b"z")]
    assert isinstance(got[0][2].data, memoryview)  # no copy of the payload
    assert [m.sequence for _, _, m in chunk_messages(chunk, {1})] == [9, 11]


@pytest.mark.parametrize("chunk, match", [
    (struct.pack("<BQ", 0x05, 50) + b"\0" * 30, "runs past the chunk"),
    (struct.pack("<BQ", 0x05, 10) + b"\0" * 10, "message record of 10 bytes"),
    (b"\x05\x00\x00", "record header at byte 0 runs past"),
])
def test_broken_chunk_records_are_errors(chunk, match):
    with pytest.raises(McapError, match=match):
        chunk_messages(chunk, None)


def test_chunk_index_pointing_elsewhere_is_an_error():
    data = _log([("/a", i, b"x" * 50) for i in range(20)], chunk_size=64)
    f = io.BytesIO(data)
    summary = make_reader(f).get_summary()
    ci = summary.chunk_indexes[3]
    summary.chunk_indexes[3] = type(ci)(**{**ci.__dict__, "chunk_start_offset": ci.chunk_start_offset + 1})
    with pytest.raises(McapError, match="no chunk record at byte"):
        list(iter_indexed(f, summary))



def _read_linear(data: bytes, topics, ours: bool):
    """(messages, error type name or None) reading `data` in file order: iter_linear or the library's."""
    from mcap.reader import NonSeekingReader

    from tritool.data.sources.mcap.read import iter_linear

    f = io.BytesIO(data)
    it = iter_linear(f, topics) if ours else NonSeekingReader(f, validate_crcs=True).iter_messages(
        topics=topics, log_time_order=False)
    out = []
    try:
        for sch, ch, m in it:
            out.append((ch.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data), sch.name if sch else None))
    except Exception as e:  # noqa: BLE001 - a cut file: both readers must stop the same way
        return out, type(e).__name__
    return out, None


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
@pytest.mark.parametrize("topics", [None, ["/a", "/c"], ["/nope"]])
@pytest.mark.parametrize("cut", [None, 0.6])
def test_linear_reading_yields_what_the_library_yields(compression, topics, cut):
    """iter_linear (files without a summary, read in file order through the bounded chunk decompression)
    against the library's NonSeekingReader: the same messages in the same order, for whole files and for
    files cut short (then the same messages before the cut and the same error)."""
    data = _log(_overlapping_messages(), compression)
    if cut:
        data = data[: int(len(data) * cut)]
    ours, lib = _read_linear(data, topics, True), _read_linear(data, topics, False)
    assert ours == lib
    if topics is None:
        assert (len(ours[0]) == 120 and ours[1] is None) if not cut else (40 < len(ours[0]) < 120 and ours[1])
