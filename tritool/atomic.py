"""Write-to-temp-then-rename, so a killed process never leaves a half-written file."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Iterator


def tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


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
    """Delete temp files left by a killed run; returns how many."""
    n = 0
    for p in Path(folder).glob(".*.tmp"):
        p.unlink(missing_ok=True)
        n += 1
    return n
