"""How every source adapter opens and reads its input files (images, depth PNGs, tables, MCAP logs,
TFRecords, Parquet): regular files only, and never more bytes than the file's stat says it holds.

A source folder is untrusted: an image path may be a symlink to /dev/zero (read without bound: 2.2 GB RSS,
then a MemoryError) or a FIFO (open() blocks for ever). Files are opened with O_NONBLOCK, so a FIFO
without a writer does not block the open, and refused unless fstat says a regular file; a read takes
exactly the stat size (a file growing meanwhile is cut there, one shrinking is refused).
"""

from __future__ import annotations

import fcntl
import os
import stat
from pathlib import Path
from typing import BinaryIO

from tritool.errors import TritoolError

_KINDS = ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"))


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def open_source_file(path: str | Path, what: str = "file") -> BinaryIO:
    """`path` opened for binary reading, if it is (or links to) a regular file; otherwise one TritoolError
    naming it and what it is. OSError (missing, no permission) is raised as is, for the caller to word."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise TritoolError(f"is {_kind(mode)}, not a regular file: a {what} must be a file", path)
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def check_source_file(path: str | Path, what: str = "file") -> None:
    """open_source_file's check alone, for readers that open the path themselves (pyarrow's Parquet reader)."""
    open_source_file(path, what).close()


def read_source_file(path: str | Path, what: str = "file") -> bytes:
    """The whole content of a regular file, at most its stat size (open_source_file's rules)."""
    with open_source_file(path, what) as f:
        size = os.fstat(f.fileno()).st_size
        data = f.read(size)
    if len(data) != size:
        raise TritoolError(f"{what} shrank while it was read ({len(data)} of {size} bytes)", path)
    return data


def read_json_file(path: str | Path, what: str = "JSON file"):
    """The value of a JSON file read by read_source_file; one TritoolError naming the file when it cannot be
    read, is not UTF-8 JSON, or nests deeper than Python's parser recurses (source metadata is shallow)."""
    import json

    try:
        return json.loads(read_source_file(path, what))
    except RecursionError:
        raise TritoolError(f"{what}: JSON nested too deeply", path) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TritoolError(f"{what}: not valid JSON ({e})", path) from None
    except OSError as e:
        raise TritoolError(f"cannot read {what} ({e.strerror or e})", path) from None


def relative_name_problem(name) -> str | None:
    """Why a file name read from a source's metadata cannot name a file inside the source folder (None:
    it can): missing, not text, a NUL, absolute, or a `..` part. Checked on the name, not the resolved path:
    the folder's subfolders may be links to other disks."""
    from pathlib import PurePosixPath

    if not isinstance(name, str) or not name:
        return "is missing or not a string"
    if "\x00" in name:
        return "contains a NUL character"
    if PurePosixPath(name).is_absolute() or Path(name).is_absolute():
        return "is an absolute path"
    if ".." in PurePosixPath(name).parts:
        return "has a '..' part"
    return None


def read_record_file(path: str | Path, what: str, max_bytes: int | None = None):
    """read_source_file for a file one record needs (an image, a point cloud): bytes, or that record's
    BadRecord naming the file ("cannot read <what> (<why>)", not a regular file, over `max_bytes`), which
    ingest skips under --skip-bad."""
    from tritool.data.sources.base import BadRecord

    try:
        with open_source_file(path, what) as f:
            size = os.fstat(f.fileno()).st_size
            if max_bytes is not None and size > max_bytes:
                return BadRecord(str(path), f"{what} of {size} bytes is over the {max_bytes} byte limit")
            data = f.read(size)
    except OSError as e:
        return BadRecord(str(path), f"cannot read {what} ({e.strerror or e})")
    except TritoolError as e:
        return BadRecord(str(path), e.message)
    if len(data) != size:
        return BadRecord(str(path), f"{what} shrank while it was read ({len(data)} of {size} bytes)")
    return data
