"""Messages of an indexed MCAP file in log-time order, chunk by chunk: the hot loop of MCAP ingest.

`iter_indexed(f, summary, topics)` yields the same (schema, channel, message) tuples, in the same order, as
`mcap`'s `SeekingReader.iter_messages(topics, log_time_order=True)` (test: tests/data/test_mcap_read.py),
with the library's own records and summary. The reader was the largest single part of MCAP ingest's main
thread; three things make raw iteration ~1.5x cheaper (benchmark logs: 0.13 s against 0.20 s for 266 MB):

- the chunk CRC-32 is computed by ISA-L (`isal`, ~30 GB/s here) instead of zlib 1.2.13 (~3.6 GB/s);
- each message's data is a zero-copy `memoryview` into the decompressed chunk (the library copies every
  message out of a `BytesIO`); the chunk stays alive while any of its messages does;
- the log-time merge orders plain tuples (log_time, chunk offset, index) in `heapq`, the library's key, not
  Python objects with a `__lt__`.

Chunk framing (opcode 0x06, then compression, sizes, CRC) is read by `mcap.records.Chunk.read`; inside a
decompressed chunk, records are opcode (u8), length (u64), body; a Message body is channel id (u16),
sequence (u32), log time (u64), publish time (u64), data (MCAP spec, "Message"). Every length is checked
against the chunk, so a chunk without a CRC cannot make the loop read past it.

Memory is bounded by `max_chunk_bytes` (DEFAULT_MAX_CHUNK_MB, the ingest option --max-chunk-mb): a chunk
whose record declares more decompressed bytes is refused before anything is decompressed (a 600 kB chunk
can really hold 2 GiB of zeros), the decompressors are themselves bounded by the declared size (a zstd
frame header or an lz4 stream that claims or produces more is refused, never allocated), and chunks that
overlap in time, held at once by the log-time merge, may not hold more than the limit together. Files
without a summary are read linearly by `iter_linear`, through the same bounded decompression (the
library's NonSeekingReader decompresses whatever a chunk claims).
"""

from __future__ import annotations

import heapq
import io
import struct
from typing import BinaryIO, Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError, UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import Chunk, Message
from mcap.stream_reader import CRCValidationError

_RECORD = struct.Struct("<BQ")  # opcode, length
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MESSAGE_HEAD = _MESSAGE.size  # 22 bytes before the data

# Decompressed MCAP chunk data held at once (one chunk, or the chunks overlapping in time that the log-time
# merge holds). Real writers make chunks of ~1-8 MB (a raw image message can make one larger); 256 MB
# matches the image look-ahead budget (mcap/source.py max_pending_mb), so ingest stays within ~0.5 GB.
DEFAULT_MAX_CHUNK_MB = 256
DEFAULT_MAX_CHUNK_BYTES = DEFAULT_MAX_CHUNK_MB << 20
# Bytes a chunk record may have beyond its decompressed size (record fields, a codec's framing of
# incompressible data), before its data is read.
_RECORD_SLACK = 1 << 20


class ChunkTooLarge(McapError):
    """A chunk (or the chunks held at once) over the decompressed-size limit."""


def _too_large(what: str, nbytes: int, limit: int) -> ChunkTooLarge:
    return ChunkTooLarge(f"{what} {nbytes / 2**20:.1f} MB decompressed, over the limit of {limit / 2**20:g} MB "
                         "(--max-chunk-mb raises it)")


def crc32(data) -> int:
    """CRC-32 (IEEE, zlib's), as MCAP records it."""
    from isal import isal_zlib

    return isal_zlib.crc32(data)


def decompress_chunk(chunk: Chunk, validate_crc: bool = True,
                     max_bytes: int | None = DEFAULT_MAX_CHUNK_BYTES) -> bytes:
    """A Chunk record's records, decompressed and checked against its uncompressed size and CRC (0 = none).
    Never allocates more than the record's uncompressed size, which must be at most `max_bytes` (None: no
    limit): a zstd frame header claiming more is refused, lz4 output is cut there."""
    size = chunk.uncompressed_size
    if max_bytes is not None and size > max_bytes:
        raise _too_large("chunk holds", size, max_bytes)
    if chunk.compression == "zstd":
        import zstandard

        try:  # the frame header's own size claim decides zstd's allocation, whatever max_output_size says
            claimed = zstandard.frame_content_size(chunk.data)
        except zstandard.ZstdError as e:
            raise McapError(f"chunk is not zstd data ({e})") from None
        if claimed > size:
            raise McapError(f"chunk's zstd frame claims {claimed} bytes, its record says {size}")
        try:
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size)
        except zstandard.ZstdError as e:  # e.g. more data than the record's size, or corrupt
            raise McapError(f"chunk's zstd data does not decompress to the {size} bytes its record says ({e})") from None
    elif chunk.compression == "lz4":
        import lz4.frame

        lz4_stream = lz4.frame.LZ4FrameDecompressor()
        try:
            data = lz4_stream.decompress(chunk.data, max_length=size)
        except RuntimeError as e:  # lz4's error for corrupt frames
            raise McapError(f"chunk's lz4 data is corrupt ({e})") from None
        if not lz4_stream.eof:
            raise McapError(f"chunk's lz4 data does not end at the {size} bytes its record says (more, or cut short)")
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise UnsupportedCompressionError(chunk.compression)
    if len(data) != chunk.uncompressed_size:
        raise McapError(f"chunk decompresses to {len(data)} bytes, its record says {chunk.uncompressed_size}")
    if validate_crc and chunk.uncompressed_crc != 0:
        actual = crc32(data)
        if actual != chunk.uncompressed_crc:
            raise CRCValidationError(expected=chunk.uncompressed_crc, actual=actual, record=chunk)
    return data


def chunk_messages(data: bytes, channel_ids: set[int] | None) -> list[tuple[int, int, Message]]:
    """(log_time, index in chunk, Message) of every message in decompressed chunk records `data` whose
    channel is in `channel_ids` (None: all), in file order."""
    view = memoryview(data)
    end = len(data)
    pos = 0
    out = []
    index = 0
    while pos < end:
        if pos + 9 > end:
            raise McapError(f"chunk record header at byte {pos} runs past the chunk ({end} bytes)")
        opcode, length = _RECORD.unpack_from(data, pos)
        body = pos + 9
        pos = body + length
        if pos > end:
            raise McapError(f"chunk record at byte {body - 9} ({length} bytes) runs past the chunk ({end} bytes)")
        if opcode != Opcode.MESSAGE:
            continue  # Schema and Channel records repeat the summary's
        if length < _MESSAGE_HEAD:
            raise McapError(f"message record of {length} bytes (at least {_MESSAGE_HEAD})")
        channel_id, sequence, log_time, publish_time = _MESSAGE.unpack_from(data, body)
        if channel_ids is None or channel_id in channel_ids:
            out.append((log_time, index, Message(channel_id=channel_id, log_time=log_time,
                                                 data=view[body + _MESSAGE_HEAD:pos],
                                                 publish_time=publish_time, sequence=sequence)))
        index += 1
    return out


def read_chunk(f: BinaryIO, chunk_start_offset: int, max_bytes: int | None = DEFAULT_MAX_CHUNK_BYTES) -> Chunk:
    f.seek(chunk_start_offset, io.SEEK_SET)
    head = f.read(9)
    if len(head) < 9 or head[0] != Opcode.CHUNK:
        raise McapError(f"no chunk record at byte {chunk_start_offset} (the chunk index points there)")
    length = _RECORD.unpack(head)[1]
    if max_bytes is not None and length > max_bytes + _RECORD_SLACK:
        raise _too_large(f"chunk record at byte {chunk_start_offset} has", length, max_bytes)
    return Chunk.read(ReadDataStream(f))


def iter_indexed(f: BinaryIO, summary, topics: Iterable[str] | None = None,
                 validate_crcs: bool = True, max_chunk_bytes: int | None = DEFAULT_MAX_CHUNK_BYTES) -> Iterator[tuple]:
    """(schema | None, channel, Message) of `topics` (None: all) from an MCAP file with chunk indexes
    (`summary` from `make_reader(f).get_summary()`), in log-time order; ties go by chunk offset, then by
    position in the chunk, as in the library. Chunks are read only when their start time comes up, so at
    most the chunks that overlap in time are held at once: together at most `max_chunk_bytes` decompressed
    (ChunkTooLarge otherwise; None: no limit)."""
    wanted = None if topics is None else set(topics)
    channel_ids = None if wanted is None else {cid for cid, ch in summary.channels.items() if ch.topic in wanted}
    # Heap entries: (time, chunk offset, index, payload); index -1 marks a chunk not yet read. (time, chunk
    # offset, index) is unique, so payloads are never compared.
    heap = []
    for ci in summary.chunk_indexes:
        if channel_ids is not None and ci.message_index_offsets and not (channel_ids & ci.message_index_offsets.keys()):
            continue
        heap.append((ci.message_start_time, ci.chunk_start_offset, -1, None))
    heapq.heapify(heap)
    channels, schemas = summary.channels, summary.schemas
    held = 0  # decompressed bytes of the chunks whose messages are still in the heap
    unread: dict[int, list[int]] = {}  # chunk offset -> [its messages still in the heap, its size]
    while heap:
        time_ns, offset, index, message = heapq.heappop(heap)
        if index >= 0:
            left = unread[offset]
            left[0] -= 1
            if not left[0]:
                held -= left[1]
                del unread[offset]
            channel = channels[message.channel_id]
            yield (schemas[channel.schema_id] if channel.schema_id else None), channel, message
            continue
        chunk = read_chunk(f, offset, max_chunk_bytes)
        if max_chunk_bytes is not None and chunk.uncompressed_size > max_chunk_bytes:
            raise _too_large(f"chunk at byte {offset} holds", chunk.uncompressed_size, max_chunk_bytes)
        if max_chunk_bytes is not None and held + chunk.uncompressed_size > max_chunk_bytes:
            raise _too_large(f"chunks overlapping in time (at byte {offset}) hold", held + chunk.uncompressed_size,
                             max_chunk_bytes)
        data = decompress_chunk(chunk, validate_crcs, max_chunk_bytes)
        del chunk  # its compressed bytes
        messages = chunk_messages(data, channel_ids)
        if messages:
            unread[offset] = [len(messages), len(data)]
            held += len(data)
        for log_time, i, msg in messages:
            if msg.channel_id not in channels:
                raise McapError(f"message on channel {msg.channel_id}, which the summary does not list")
            heapq.heappush(heap, (log_time, offset, i, msg))


def iter_linear(f: BinaryIO, topics: Iterable[str] | None = None, validate_crcs: bool = True,
                max_chunk_bytes: int | None = DEFAULT_MAX_CHUNK_BYTES) -> Iterator[tuple]:
    """(schema | None, channel, Message) of `topics` (None: all) in file order, for files without a usable
    summary (truncated, still being recorded, no chunk indexes): what the library's
    `NonSeekingReader(f, validate_crcs).iter_messages(topics, log_time_order=False)` yields, with chunks
    decompressed by decompress_chunk (bounded by `max_chunk_bytes`; so is every record's length)."""
    from mcap.records import Channel, Schema
    from mcap.stream_reader import StreamReader

    wanted = None if topics is None else set(topics)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    limit = None if max_chunk_bytes is None else max_chunk_bytes + _RECORD_SLACK
    reader = StreamReader(f, emit_chunks=True, validate_crcs=validate_crcs, record_size_limit=limit)

    def chunk_records(chunk: Chunk):
        data = decompress_chunk(chunk, validate_crcs, max_chunk_bytes)
        stream, end = ReadDataStream(io.BytesIO(data)), len(data)
        while stream.count < end:
            if stream.count + 9 > end:
                raise McapError(f"chunk record header at byte {stream.count} runs past the chunk ({end} bytes)")
            opcode, length = stream.read1(), stream.read8()
            if stream.count + length > end:
                raise McapError(f"chunk record ({length} bytes) runs past the chunk ({end} bytes)")
            start = stream.count
            if opcode == Opcode.SCHEMA:
                yield Schema.read(stream)
            elif opcode == Opcode.CHANNEL:
                yield Channel.read(stream)
            elif opcode == Opcode.MESSAGE:
                if length < _MESSAGE_HEAD:
                    raise McapError(f"message record of {length} bytes (at least {_MESSAGE_HEAD})")
                yield Message.read(stream, length)
            rest = length - (stream.count - start)  # the rest of the record (all of an unknown one)
            if rest < 0:
                raise McapError(f"chunk record (opcode {opcode}) is longer than its length field ({length} bytes)")
            stream.read(rest)

    def records():
        for record in reader.records:
            if isinstance(record, Chunk):
                yield from chunk_records(record)
            else:
                yield record

    for record in records():
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.schema_id != 0 and record.schema_id not in schemas:
                raise McapError(f"no schema record found with id {record.schema_id}")
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise McapError(f"no channel record found with id {record.channel_id}")
            if wanted is not None and channel.topic not in wanted:
                continue
            yield (schemas[channel.schema_id] if channel.schema_id else None), channel, record
