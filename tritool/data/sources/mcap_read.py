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


def crc32(data) -> int:
    """CRC-32 (IEEE, zlib's), as MCAP records it."""
    from isal import isal_zlib

    return isal_zlib.crc32(data)


def decompress_chunk(chunk: Chunk, validate_crc: bool = True) -> bytes:
    """A Chunk record's records, decompressed and checked against its uncompressed size and CRC (0 = none)."""
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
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


def read_chunk(f: BinaryIO, chunk_start_offset: int) -> Chunk:
    f.seek(chunk_start_offset, io.SEEK_SET)
    head = f.read(9)
    if len(head) < 9 or head[0] != Opcode.CHUNK:
        raise McapError(f"no chunk record at byte {chunk_start_offset} (the chunk index points there)")
    return Chunk.read(ReadDataStream(f))


def iter_indexed(f: BinaryIO, summary, topics: Iterable[str] | None = None,
                 validate_crcs: bool = True) -> Iterator[tuple]:
    """(schema | None, channel, Message) of `topics` (None: all) from an MCAP file with chunk indexes
    (`summary` from `make_reader(f).get_summary()`), in log-time order; ties go by chunk offset, then by
    position in the chunk, as in the library. Chunks are read only when their start time comes up, so at
    most the chunks that overlap in time are held at once."""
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
    while heap:
        time_ns, offset, index, message = heapq.heappop(heap)
        if index >= 0:
            channel = channels[message.channel_id]
            yield (schemas[channel.schema_id] if channel.schema_id else None), channel, message
            continue
        data = decompress_chunk(read_chunk(f, offset), validate_crcs)
        for log_time, i, msg in chunk_messages(data, channel_ids):
            if msg.channel_id not in channels:
                raise McapError(f"message on channel {msg.channel_id}, which the summary does not list")
            heapq.heappush(heap, (log_time, offset, i, msg))
