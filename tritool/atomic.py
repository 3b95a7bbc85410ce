"""Write-to-temp-then-rename, so a killed process never leaves a half-written file; and the lock that keeps
two tritool processes from writing into one output folder at once.

Temp files are named `.tritool-tmp-<name>.<pid>.tmp` (TMP_PREFIX): stale-temp cleanup removes only names of
that form, never a user's own `.something.tmp`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
from pathlib import Path
from typing import Iterator

from tritool.errors import TritoolError

TMP_PREFIX = ".tritool-tmp-"
_TMP_RE = re.compile(r"^\.tritool-tmp-.+\.[0-9]+\.tmp$")
LOCK_NAME = ".tritool-lock"


def tmp_name(path: Path) -> Path:
    return path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}.tmp")


def is_tmp_name(name: str) -> bool:
    """True for the names tmp_name gives (and nothing a user is likely to have named a file)."""
    return _TMP_RE.match(name) is not None


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(path: str | Path, data: bytes, fsync: bool = True) -> None:
    """fsync=False leaves durability to the caller (e.g. ingest fsyncs a whole run's files at once)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())


def write_json_atomic(path: str | Path, obj, compact: bool = False, fsync: bool = True) -> None:
    """indent=2 for files people read; compact=True for big machine-written ones (json's C encoder: the
    indenting one is pure Python, ~0.9 ms per unit of a 100-unit MCAP manifest)."""
    text = json.dumps(obj) if compact else json.dumps(obj, indent=2, sort_keys=False)
    write_bytes_atomic(path, (text + "\n").encode(), fsync=fsync)


def remove_stale_tmp(folder: str | Path) -> int:
    """Delete the temp files a killed tritool run left in `folder` (only names tmp_name gives: a user's own
    `.notes.tmp` stays); returns how many. Callers hold the folder's lock (lock_folder), so no other
    tritool process is writing them."""
    n = 0
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    for entry in os.scandir(folder):
        if is_tmp_name(entry.name) and not entry.is_dir(follow_symlinks=False):
            Path(entry.path).unlink(missing_ok=True)
            n += 1
    return n


@contextlib.contextmanager
def lock_folder(folder: str | Path, what: str = "output folder") -> Iterator[Path]:
    """Hold an exclusive lock on `folder` (flock on `folder/.tritool-lock`, created if needed) for the
    block: a second tritool process writing into the same folder (e.g. `--part 1/2` and `--part 2/2` at
    once) fails at once with one line instead of both finishing with half a manifest. The lock goes with
    the process (also when it is killed); the lock file stays, empty."""
    import fcntl

    folder = Path(folder)
    path = folder / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise TritoolError(f"cannot create the lock file {LOCK_NAME} ({e.strerror or e})", folder) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise TritoolError(f"another tritool process is writing to this {what} (it holds {LOCK_NAME}); "
                                   "wait for it to finish or use another folder", folder) from None
            raise TritoolError(f"cannot lock {LOCK_NAME} ({e.strerror or e})", folder) from None
        yield path
    finally:
        os.close(fd)  # releases the lock
