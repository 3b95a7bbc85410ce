"""TFRecord framing without TensorFlow: read and write records, checking both masked CRC32C values.

Each record is::

    u64 length (little endian) | u32 masked_crc32c(length bytes) | payload | u32 masked_crc32c(payload)

with ``masked(crc) = ((crc >> 15) | (crc << 17)) + 0xA282EAD8  (mod 2**32)`` and CRC32C the Castagnoli
polynomial. CRC32C comes from `google-crc32c` (C implementation) when installed, else from the small
table implementation below (same results, ~100x slower; fine for tests, slow for real logs).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import BinaryIO, Iterator

from tritool.data.sources.files import open_source_file
from tritool.errors import TritoolError

_MASK_DELTA = 0xA282EAD8
# A length above this is treated as corruption rather than attempted (a Waymo frame is ~1-10 MB).
MAX_RECORD_BYTES = 1 << 31

_TABLE = []
for _i in range(256):
    _c = _i
    for _ in range(8):
        _c = (_c >> 1) ^ 0x82F63B78 if _c & 1 else _c >> 1
    _TABLE.append(_c)
del _i, _c


def crc32c_py(data: bytes) -> int:
    """CRC32C (Castagnoli, reflected 0x82F63B78), table-driven pure Python (~5 MB/s)."""
    crc = 0xFFFFFFFF
    table = _TABLE
    for b in bytes(data):
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


try:  # pragma: no cover - which branch runs depends on the environment
    import google_crc32c as _gcrc

    def crc32c(data: bytes) -> int:
        return _gcrc.value(bytes(data))

    CRC32C_IMPLEMENTATION = f"google-crc32c ({_gcrc.implementation})"
except ImportError:  # pragma: no cover
    crc32c = crc32c_py
    CRC32C_IMPLEMENTATION = "pure python table"


def masked_crc32c(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def scan_records(path: str | Path, verify: bool = True) -> Iterator[tuple[int, int, bytes | None, str | None]]:
    """Yield (record index, byte offset, payload, problem) per record, streaming (one record in memory).

    problem is None for a good record. A bad *data* CRC yields (i, offset, None, reason) and scanning
    goes on (the length was intact, so the next record is found); a bad length CRC, an impossible length
    or a truncated record yields one final problem and stops (the framing is lost).
    """
    path = Path(path)
    try:
        f: BinaryIO = open_source_file(path, "TFRecord file")
    except OSError as e:
        raise TritoolError(f"cannot open ({e.strerror})", path) from None
    with f:
        size = os.fstat(f.fileno()).st_size
        index = 0
        while True:
            offset = f.tell()
            head = f.read(12)
            if not head:
                return
            if len(head) < 12:
                yield index, offset, None, f"truncated TFRecord: {len(head)} of 12 header bytes at the end"
                return
            (length,) = struct.unpack("<Q", head[:8])
            (len_crc,) = struct.unpack("<I", head[8:])
            if verify and masked_crc32c(head[:8]) != len_crc:
                yield index, offset, None, "bad TFRecord length CRC (corrupt file; cannot find later records)"
                return
            if length > MAX_RECORD_BYTES or offset + 16 + length > size:
                yield index, offset, None, (
                    f"truncated TFRecord: record of {length} bytes runs past the end of the file ({size} bytes)"
                )
                return
            payload = f.read(length)
            tail = f.read(4)
            if len(payload) != length or len(tail) != 4:
                yield index, offset, None, "truncated TFRecord payload"
                return
            if verify and masked_crc32c(payload) != struct.unpack("<I", tail)[0]:
                yield index, offset, None, "bad TFRecord data CRC (corrupt record)"
            else:
                yield index, offset, payload, None
            index += 1


def iter_records(path: str | Path, verify: bool = True) -> Iterator[bytes]:
    """Payloads of every record; TritoolError naming file, record and byte offset on the first problem."""
    for index, offset, payload, problem in scan_records(path, verify):
        if problem is not None:
            raise TritoolError(problem, f"{path} record {index} (byte {offset})")
        yield payload


def encode_record(payload: bytes) -> bytes:
    length = struct.pack("<Q", len(payload))
    return b"".join(
        [length, struct.pack("<I", masked_crc32c(length)), payload, struct.pack("<I", masked_crc32c(payload))]
    )


def write_records(path: str | Path, payloads) -> None:
    """Write payloads as a TFRecord file (atomically: temp name + rename)."""
    from tritool.atomic import atomic_path

    with atomic_path(Path(path)) as tmp:
        with open(tmp, "wb") as f:
            for p in payloads:
                f.write(encode_record(p))
