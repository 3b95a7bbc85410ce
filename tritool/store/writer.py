"""Shard writing: size-limited Arrow IPC files under temp names, renamed when complete, hashed as they grow.

`ShardWriter` writes one unit's rows (the caller's Arrow schema and row function: frames,
`tritool.data.schema.FrameShardWriter`; tokens, export-tokens') into `<unit>-NNNNN.arrow`; each shard is
fsynced by its writer's thread once renamed, without the unit waiting for it; `sync_files` fsyncs a run's
shards and part records together (cheap by then) before the manifest is written. `sha256_file` is the one file hash every reader and writer uses.
"""

from __future__ import annotations

import hashlib
import mmap
import os
import re
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import pyarrow as pa

from tritool.atomic import atomic_path
from tritool.errors import TritoolError

DEFAULT_MAX_SHARD_BYTES = 512 * 1024 * 1024


def safe_name(unit: str) -> str:
    """A filesystem-safe, deterministic file stem for a unit id."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", unit).strip("._") or "unit"
    if stem != unit:  # keep distinct units distinct after sanitising
        stem = f"{stem}_{hashlib.sha1(unit.encode()).hexdigest()[:8]}"
    return stem


class _ReadBackSha256:
    """sha256 of a file as it grows, read back from the page cache: each newly written stretch of 256 kB or
    more through a window mapped over it (no copy) and unmapped at once, smaller ones and whole files
    through one reused buffer. Memory stays at one window or `chunk` whatever the file size (an mmap of the
    whole shard counts every page in the process's RSS: 331 MB peak instead of ~140 MB on a 199 MB MCAP
    log, benchmarks/mcap_ingest.py)."""

    def __init__(self, path: Path, chunk: int = 1 << 20):
        self.file = open(path, "rb", buffering=0)
        self.hash = hashlib.sha256()
        self._chunk = chunk
        self._view: memoryview | None = None  # allocated on first use: most shards only need mapped windows
        self._map = True

    def update_to(self, end: int | None = None) -> None:
        """Hash the bytes from where the last call stopped up to offset `end` (None: the end of the file)."""
        pos = self.file.tell()
        if end is not None and end - pos >= 1 << 18 and self._map:
            # A window mapped over the page cache (no copy), unmapped at once: RSS stays at one window.
            start = pos - pos % mmap.ALLOCATIONGRANULARITY
            try:
                window = mmap.mmap(self.file.fileno(), end - start, access=mmap.ACCESS_READ, offset=start)
            except OSError:  # a file system without mmap: read it back instead, from here on
                self._map = False
            else:
                with window, memoryview(window) as view:
                    self.hash.update(view[pos - start:])
                self.file.seek(end)
                return
        if self._view is None:
            self._view = memoryview(bytearray(self._chunk))
        while end is None or self.file.tell() < end:
            want = self._chunk if end is None else min(self._chunk, end - self.file.tell())
            n = self.file.readinto(self._view[:want])
            if not n:
                break
            self.hash.update(self._view[:n])

    def close(self) -> None:
        self.file.close()


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = _ReadBackSha256(path, chunk)
    try:
        h.update_to()
    finally:
        h.close()
    return h.hash.hexdigest()


class ShardWriter:
    """Writes one unit's rows into size-limited shards `<stem>-NNNNN.arrow` (temp name + rename).

    `schema` is the shards' Arrow schema, `to_row(item)` one row of it as a dict (item.scene names the row's
    scene); tritool.data.schema.FrameShardWriter is the frame writer. Rows become record batches in
    the calling thread; one background thread writes them, keeps the shard's sha256 up to date (reading each
    batch back from the page cache), finishes the shard and, once it is renamed, fsyncs it while the caller
    goes on. Arrow's writes, hashlib and fsync run without the GIL, so the disk copy, the hash and the flush
    overlap the adapter's Python instead of following it. Batches wait for that thread while they hold
    more than `max_pending_bytes`, so memory stays bounded; its errors surface in the next write() or
    close()."""

    def __init__(self, out_dir: Path, unit: str, max_bytes: int = DEFAULT_MAX_SHARD_BYTES, *,
                 schema: pa.Schema, to_row: Callable[[object], dict], max_pending_bytes: int = 8 << 20):
        self.out_dir = Path(out_dir)
        self.schema = schema
        self._row_type = pa.struct(list(schema))
        self.to_row = to_row
        self.stem = safe_name(unit)
        self.max_bytes = max_bytes
        self.max_pending_bytes = max_pending_bytes
        self.shards: list[dict] = []
        self._index = 0
        self._sink = self._writer = self._ctx = self._tmp = self._hash = None
        self._io: ThreadPoolExecutor | None = None
        self._pending: deque[tuple[Future, Path, int]] = deque()  # (background write, its shard, its bytes)
        self._pending_bytes = 0
        self._fsyncs: list[tuple[Future, Path]] = []  # of the shards finished so far (close_then checks them)
        self._rows = 0
        self._bytes = 0
        self._scenes: list[str] = []

    def _open(self):
        path = self.out_dir / f"{self.stem}-{self._index:05d}.arrow"
        if os.path.lexists(path):  # a killed run's shard is replaced; anyone else's file is not
            _refuse_foreign_file(path, self.schema)
        self._ctx = atomic_path(path)
        self._tmp = self._ctx.__enter__()
        self._path = path
        self._sink = pa.OSFile(str(self._tmp), "wb")
        self._writer = pa.ipc.new_file(self._sink, self.schema)
        self._hash = _ReadBackSha256(self._tmp)
        if self._io is None:
            self._io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="shard-writer")
        self._rows = self._bytes = 0
        self._scenes = []

    def write(self, frame) -> None:
        if self._writer is None:
            self._open()
        # One struct value, then its fields as columns: same batch as from_pylist, 40 us (~20%) less per
        # frame (from_pylist converts column by column in Python).
        batch = pa.RecordBatch.from_struct_array(pa.array([self.to_row(frame)], type=self._row_type))
        self._submit(_write_batch, self._writer, self._sink, self._hash, batch, nbytes=batch.nbytes)
        self._rows += 1
        self._bytes += batch.nbytes
        if not self._scenes or self._scenes[-1] != frame.scene:
            if frame.scene not in self._scenes:
                self._scenes.append(frame.scene)
        if self._bytes >= self.max_bytes:
            self._close_current()

    def _submit(self, fn, *args, nbytes: int = 0) -> None:
        self._pending.append((self._io.submit(fn, *args), self._path, nbytes))
        self._pending_bytes += nbytes
        while self._pending and self._pending_bytes > self.max_pending_bytes:
            fut, path, n = self._pending.popleft()
            self._pending_bytes -= n
            _result(fut, path)

    def _drain(self, raise_errors: bool = True) -> None:
        while self._pending:
            fut, path, n = self._pending.popleft()
            self._pending_bytes -= n
            if raise_errors:
                _result(fut, path)
            else:
                fut.exception()  # waits; the error that is being handled already says what went wrong

    @property
    def rows(self) -> int:
        """Rows written so far, over all shards."""
        return sum(s["rows"] for s in self.shards) + (self._rows if self._writer is not None else 0)

    def _close_current(self):
        if self._writer is None:
            return
        self._submit(_finish_shard, self._writer, self._sink, self._hash)
        self._drain()
        self._shard_done()
        # Flushed to disk by the writer's thread while this process goes on with its next unit; not
        # waited for (ingest fsyncs every shard again, cheaply by then, before the manifest).
        path = self.out_dir / self.shards[-1]["file"]
        self._fsyncs.append((self._io.submit(_fsync_path, path), path))

    def _shard_done(self) -> None:
        """The finished shard (footer written, fully hashed) renamed into place and listed."""
        size = self._tmp.stat().st_size
        digest = self._hash.hash.hexdigest()
        self._ctx.__exit__(None, None, None)  # rename into place
        self.shards.append(
            {"file": self._path.name, "rows": self._rows, "bytes": size, "sha256": digest, "scenes": self._scenes}
        )
        self._writer = self._sink = self._ctx = self._hash = None
        self._index += 1

    def close(self) -> list[dict]:
        try:
            self._close_current()
        finally:
            self._shutdown(wait=False)  # its last fsync may still run
        return self.shards

    def close_then(self, then: Callable[[list[dict]], object], fsync_first: bool = True) -> Future:
        """close() in the writer's thread, then `then(shards)` there too, while the caller goes on (ingest:
        with its next unit, instead of waiting for the last batches, the shard's last hash stretch and
        its footer). With fsync_first, `then` runs once every shard is fsynced, so what it writes (ingest:
        the part record) vouches for the shards' content; without, the last shard is fsynced after `then`,
        not waited for. The future holds then's result; on any error the writer's files
        are removed, as by abort(), and the future holds the error. The writer must not be used after
        this call."""
        fut: Future = Future()
        if self._io is None:  # nothing was ever written: nothing to wait for
            fut.set_result(then(self.close()))
            return fut
        self._io.submit(self._close_in_thread, then, fut, fsync_first)
        self._shutdown(wait=False)  # the thread runs what is queued, then ends
        return fut

    def _close_in_thread(self, then, fut: Future, fsync_first: bool) -> None:
        fut.set_running_or_notify_cancel()
        last = None
        try:
            self._drain()  # every batch is written by now (one thread, in order): raises the first failure
            if fsync_first:
                for done, path in self._fsyncs:  # earlier shards' fsyncs: done by now too
                    _result(done, path)
            if self._writer is not None:
                last = self._path
                try:
                    _finish_shard(self._writer, self._sink, self._hash)
                    self._shard_done()
                    if fsync_first:
                        _fsync_path(last)
                except OSError as e:
                    raise cannot_write(e, last) from None
            result = then(self.shards)
        except BaseException as e:
            self._remove_files()
            fut.set_exception(e)
            return
        fut.set_result(result)
        if last is not None and not fsync_first:  # as in close(): not waited for; ingest fsyncs all again
            try:
                _fsync_path(last)
            except OSError:
                pass  # ingest's own fsync of every shard before the manifest reports it

    def abort(self) -> None:
        """Drop the shard being written and every shard this writer already renamed."""
        self._drain(raise_errors=False)
        self._shutdown()
        self._remove_files()

    def _remove_files(self) -> None:
        if self._writer is not None:
            for closer in (self._writer.close, self._sink.close, self._hash.close):
                try:
                    closer()
                except Exception:
                    pass
            self._ctx.__exit__(RuntimeError, None, None)
            self._writer = self._sink = self._ctx = self._hash = None
        for s in self.shards:
            (self.out_dir / s["file"]).unlink(missing_ok=True)
        self.shards = []

    def _shutdown(self, wait: bool = True) -> None:
        if self._io is not None:
            self._io.shutdown(wait=wait)
            self._io = None


def _refuse_foreign_file(path: Path, schema: pa.Schema) -> None:
    """`path` is about to be replaced: fine for a shard of this kind (a unit's earlier, unfinished try:
    also one cut short by a crash before its fsync, or left empty), refused for anything else (a user's
    own .arrow, a symlink). The schema that opens an Arrow IPC file (after its 8-byte magic) says which."""
    fmt = (schema.metadata or {}).get(b"format")
    found = None
    if not path.is_symlink():
        try:
            with open(path, "rb") as f:
                head = f.read(1 << 16)
            if not head:
                return
            if head[:6] == b"ARROW1":
                found = (pa.ipc.open_stream(pa.py_buffer(head[8:])).schema.metadata or {}).get(b"format")
        except Exception:  # not Arrow at all, or damaged: not ours to replace either way
            found = None
    if fmt is None or found != fmt:
        raise TritoolError(f"exists and is not a {fmt.decode() if fmt else 'tritool'} shard; not overwriting it "
                           "(move it away or choose another --out)", path)


def _result(fut: Future, path: Path) -> None:
    """A background write's or fsync's outcome; a failing disk (full, read-only, gone) becomes one line
    naming the file."""
    try:
        fut.result()
    except OSError as e:
        raise cannot_write(e, path) from None


def cannot_write(e: OSError, path: Path) -> TritoolError:
    """A failing disk (full, read-only, gone) as one line naming the file."""
    return TritoolError(f"cannot write ({e.strerror or e})", path)


# The writer's thread hashes what it wrote once 4 MB have gathered, not after every batch: each call into
# hashlib or mmap hands the GIL back and forth, and every hand-back costs the calling thread a wake-up.
# MCAP benchmark, 1 worker: 0.54 -> 0.50 s with 8 MB of batches allowed to wait (2 batches: 0.56 s; 8 and
# 16 MB strides: 0.53 and 0.59 s, the last stretch of each shard then holds up close()).
HASH_STRIDE = 4 << 20


def _write_batch(writer, sink, digest: _ReadBackSha256, batch: pa.RecordBatch) -> None:
    """ShardWriter's background thread: append one batch; hash what was added once HASH_STRIDE gathered."""
    writer.write_batch(batch)
    end = sink.tell()
    if end - digest.file.tell() >= HASH_STRIDE:
        digest.update_to(end)


def _finish_shard(writer, sink, digest: _ReadBackSha256) -> None:
    writer.close()  # the footer
    end = sink.tell()
    sink.close()
    digest.update_to(end)
    digest.close()


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def sync_files(paths: list[Path]) -> None:
    """fsync files (and then their folders, for the renames) in a few threads, so the disk flushes them
    in one go rather than one file at a time."""
    from concurrent.futures import ThreadPoolExecutor

    paths = [Path(p) for p in paths]
    with ThreadPoolExecutor(max_workers=8) as pool:
        for path, fut in [(p, pool.submit(_fsync_path, p)) for p in paths]:
            _result(fut, path)
    for d in sorted({p.parent for p in paths}):
        try:
            _fsync_path(d)
        except OSError:  # folders cannot be fsynced everywhere (e.g. Windows); the files are
            pass
