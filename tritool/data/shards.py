"""Frame shards: size-limited Arrow IPC files, one completion record per work unit, a manifest last.

Layout of a shards directory:
    <unit>-00000.arrow ...   Arrow IPC *file* format, one record batch per frame (random access, mmap)
    parts/<unit>.json        written atomically once all of a unit's shards are renamed into place
    manifest.json            written last, from the part records (see schemas/manifest.schema.json)

A unit is the piece of work an adapter can redo on its own (a scene, a log file). A rerun skips every
unit whose part record exists and whose shards still match their sha256; shards of a unit without a
part record are overwritten (deterministic names), so a killed ingest never leaves duplicates.
Durability: each shard is fsynced by its writer's thread once renamed, without the unit waiting for it;
all shards and part records are fsynced together (`sync_files`, cheap by then) before the manifest is
written (and the manifest itself is). A part record that outlives a crash without its shards fails the
sha256 check and its unit is redone.

Reruns and untrusted folders: a part record carries the fingerprint of the run that made it and is reused
only by a run with the same one (read_part(fingerprint=), check_other_parts); output folders are checked,
locked and cleaned of tritool's own temp files only (output_folder); ShardSet validates the manifest
(schema, shard paths inside the folder) and checks each shard's size and sha256 before its first read.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import mmap
import os
import re
import stat
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa

from tritool import __version__
from tritool.atomic import atomic_path, write_json_atomic
from tritool.data.frame import CameraImage, Frame
from tritool.data.schema import FORMAT_NAME, FORMAT_VERSION, FRAME_SCHEMA
from tritool.errors import TritoolError

MANIFEST = "manifest.json"
PARTS = "parts"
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


def _mat(a, n: int) -> list[float]:
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.size != n:
        raise ValueError(f"expected {n} values, got {a.size}")
    return a.tolist()


def frame_to_row(frame: Frame) -> dict:
    return {
        "scene": frame.scene,
        "frame_index": int(frame.frame_index),
        "timestamp_ns": int(frame.timestamp_ns),
        "T_world_ego": _mat(frame.T_world_ego, 16),
        "cameras": [
            {
                "name": c.name,
                "timestamp_ns": int(c.timestamp_ns),
                "image": bytes(c.image_bytes),
                "image_format": c.image_format,
                "width": int(c.width),
                "height": int(c.height),
                "K": _mat(c.K, 9),
                "distortion_model": c.distortion_model,
                "distortion": np.asarray(c.distortion, dtype=np.float64).reshape(-1).tolist(),
                "T_ego_cam": _mat(c.T_ego_cam, 16),
                "T_world_ego": None if c.T_world_ego is None else _mat(c.T_world_ego, 16),
                "depth": c.depth_bytes,
                "depth_scale": float(c.depth_scale),
                "extra_json": c.extra_json,
            }
            for c in frame.cameras
        ],
    }


def row_to_frame(row: dict, source_ref: str = "") -> Frame:
    cams = [
        CameraImage(
            name=c["name"],
            timestamp_ns=c["timestamp_ns"],
            image_bytes=c["image"],
            image_format=c["image_format"],
            width=c["width"],
            height=c["height"],
            K=np.asarray(c["K"], dtype=np.float64).reshape(3, 3),
            T_ego_cam=np.asarray(c["T_ego_cam"], dtype=np.float64).reshape(4, 4),
            distortion_model=c["distortion_model"],
            distortion=np.asarray(c["distortion"], dtype=np.float64),
            T_world_ego=None if c["T_world_ego"] is None else np.asarray(c["T_world_ego"]).reshape(4, 4),
            depth_bytes=c["depth"],
            depth_scale=c["depth_scale"],
            extra_json=c["extra_json"],
        )
        for c in row["cameras"]
    ]
    return Frame(
        scene=row["scene"],
        frame_index=row["frame_index"],
        timestamp_ns=row["timestamp_ns"],
        T_world_ego=np.asarray(row["T_world_ego"], dtype=np.float64).reshape(4, 4),
        cameras=cams,
        source_ref=source_ref,
    )


class ShardWriter:
    """Writes one unit's rows into size-limited shards `<stem>-NNNNN.arrow` (temp name + rename).

    Frames by default; token export passes its own schema and row function. Rows become record batches in
    the calling thread; one background thread writes them, keeps the shard's sha256 up to date (reading each
    batch back from the page cache), finishes the shard and, once it is renamed, fsyncs it while the caller
    goes on. Arrow's writes, hashlib and fsync run without the GIL, so the disk copy, the hash and the flush
    overlap the adapter's Python instead of following it. Batches wait for that thread while they hold
    more than `max_pending_bytes`, so memory stays bounded; its errors surface in the next write() or
    close()."""

    def __init__(self, out_dir: Path, unit: str, max_bytes: int = DEFAULT_MAX_SHARD_BYTES,
                 schema: pa.Schema = FRAME_SCHEMA, to_row=frame_to_row, max_pending_bytes: int = 8 << 20):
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


# ---------------------------------------------------------------------------------------------- parts


def part_path(out_dir: Path, unit: str) -> Path:
    return Path(out_dir) / PARTS / f"{safe_name(unit)}.json"


def _plain_name(name) -> bool:
    """A file name of this folder (what ShardWriter writes): no folder part, not '.', '..' or hidden."""
    return isinstance(name, str) and bool(name) and "/" not in name and "\\" not in name and not name.startswith(".")


def _load_part(p: Path) -> dict | None:
    """A part record's JSON, or None when it is unreadable (a rerun redoes its unit)."""
    try:
        rec = json.loads(p.read_bytes())
    except (OSError, ValueError, RecursionError):  # ValueError: bad JSON or bad UTF-8
        return None
    if not isinstance(rec, dict) or not isinstance(rec.get("shards", []), list) or not all(
            isinstance(s, dict) and _plain_name(s.get("file")) and isinstance(s.get("bytes"), int)
            for s in rec.get("shards", [])):
        return None
    return rec


# How each fingerprint entry is named in a refusal (source options: their flag, sources.option_label; the
# rest: `--<key with dashes>`).
FINGERPRINT_LABELS = {
    "format": "shard format",
    "source_format": "--format",
    "source": "SOURCE (resolved path)",
    "inputs": "source files (their sizes or modification times)",
    "shared_inputs": "source files every unit reads, e.g. tables (their sizes or modification times)",
    "max_shard_bytes": "--max-shard-mb (in bytes)",
    "checkpoint_sha256": "checkpoint (sha256)",
    "source_manifest_sha256": "--data (sha256 of its manifest.json)",
}


def _flat(fp: dict) -> dict:
    out = {}
    for k, v in fp.items():
        if isinstance(v, dict) and k == "options":
            out.update({f"options.{kk}": vv for kk, vv in v.items()})
        else:
            out[k] = v
    return out


def _label(key: str, source_format=None) -> str:
    if key.startswith("options."):  # a field of that format's options dataclass: named as its CLI flag
        from tritool.data.sources import option_label

        return option_label(source_format, key[len("options."):])
    return FINGERPRINT_LABELS.get(key, "--" + key.replace("_", "-"))


def _shown(v) -> str:
    text = json.dumps(v, sort_keys=True, default=str)
    return text if len(text) <= 80 else text[:77] + "..."


def fingerprint_difference(recorded, wanted: dict, ignore: tuple[str, ...] = ()) -> str | None:
    """What differs between the fingerprint a part record carries and this run's, as one phrase naming the
    first differing option (None: the same). Values are compared as JSON (tuples = lists)."""
    if not isinstance(recorded, dict):
        return "it carries no fingerprint (written by an older tritool, or not by tritool)"
    old, new = _flat(json.loads(json.dumps(recorded, default=str))), _flat(json.loads(json.dumps(wanted, default=str)))
    first = {"format": 0, "source_format": 1, "source": 2, "shared_inputs": 4, "inputs": 5}  # the most telling first
    for key in sorted(set(old) | set(new), key=lambda k: (first.get(k, 3), k)):
        if key in ignore or old.get(key) == new.get(key):
            continue
        if key in ("inputs", "shared_inputs"):
            return f"its {_label(key)} changed since it was written"
        label = _label(key, new.get("source_format"))
        return (f"it was made with {label} {_shown(old.get(key)) if key in old else '(not recorded)'}, "
                f"this run has {_shown(new.get(key)) if key in new else '(none)'}")
    return None


class StaleOutput(TritoolError):
    """A part record (or folder) made by other inputs or options than this run's."""


def _stale(p: Path, difference: str) -> StaleOutput:
    return StaleOutput(f"{difference}; rerun with the same options, use another --out, or pass --overwrite to redo it",
                       p)


def remove_unit_files(out_dir: Path, record: dict, p: Path) -> None:
    """Delete a part record and the shards it lists (plain `.arrow` names in out_dir only: a record cannot
    point this at anything else)."""
    for s in record.get("shards", []) if isinstance(record, dict) else []:
        if isinstance(s, dict) and _plain_name(s.get("file")) and s["file"].endswith(".arrow"):
            (Path(out_dir) / s["file"]).unlink(missing_ok=True)
    p.unlink(missing_ok=True)


def read_part(out_dir: Path, unit: str, verify: bool = True, fingerprint: dict | None = None,
              overwrite: bool = False) -> dict | None:
    """The completion record of a unit, or None if it is missing, unreadable or its shards no longer match:
    same size, and (verify) same sha256. A record marked `shards_fsynced` was written only after its shards
    were on disk (ShardWriter.close_then), so after a crash it exists only if they are complete: their
    sizes are checked, not their hashes (re-hashing cost ~0.9 s per GB already ingested on every resume).

    fingerprint: what this run would put in the record (inputs, format, every option that changes the
    output; see ingest.unit_fingerprint). A record made differently is never reused: StaleOutput names
    the option that differs, or with `overwrite` the record and its shards are deleted and None returned
    (the unit is redone)."""
    p = part_path(out_dir, unit)
    if not p.exists():
        return None
    rec = _load_part(p)
    if rec is None:
        return None
    if fingerprint is not None:
        difference = _record_difference(rec, fingerprint)
        if difference is not None:
            if not overwrite:
                raise _stale(p, difference)
            remove_unit_files(out_dir, rec, p)
            return None
    for s in rec.get("shards", []):
        f = Path(out_dir) / s["file"]
        try:
            size = f.stat().st_size
        except OSError:
            return None
        if size != s["bytes"]:
            return None
        if verify and not rec.get("shards_fsynced") and sha256_file(f) != s.get("sha256"):
            return None
    return rec


def _record_difference(rec: dict, fingerprint: dict, ignore: tuple[str, ...] = ()) -> str | None:
    """fingerprint_difference of a part record against this run's, worded as every refusal words it: a
    record made by another kind of run (other format, source or options) is "another run's output", one
    whose own source files changed says so."""
    difference = fingerprint_difference(rec.get("fingerprint"), fingerprint, ignore=("inputs", *ignore))
    if difference is not None:
        return f"this folder holds another run's output ({rec.get('unit')!r}: {difference})"
    return fingerprint_difference(rec.get("fingerprint"), fingerprint, ignore=ignore)


def other_parts(out_dir: Path, units: set[str]) -> list[tuple[Path, dict]]:
    """(path, record) of the readable part records in out_dir/parts of units other than `units` (this
    run's), in file-name order; unreadable ones are left out (and alone)."""
    parts = Path(out_dir) / PARTS
    if not parts.is_dir():
        return []
    mine = {f"{safe_name(u)}.json" for u in units}
    found = []
    for p in sorted(parts.glob("*.json")):
        rec = None if p.name in mine else _load_part(p)
        if rec is not None:
            found.append((p, rec))
    return found


def check_other_parts(out_dir: Path, units: set[str], fingerprint: dict, overwrite: bool = False) -> int:
    """Part records in out_dir/parts of units other than `units` (this run's) must come from the same kind
    of run: same format, source and output options (their own inputs are not compared here: other units,
    e.g. of another --part; see ingest.earlier_records). Raises StaleOutput naming the first difference, or
    with `overwrite` deletes those records and their shards; returns how many were deleted. Unreadable
    records are left alone."""
    removed = 0
    for p, rec in other_parts(out_dir, units):
        if fingerprint_difference(rec.get("fingerprint"), fingerprint, ignore=("inputs",)) is None:
            continue
        if not overwrite:
            raise _stale(p, _record_difference(rec, fingerprint))
        remove_unit_files(out_dir, rec, p)
        removed += 1
    return removed


def check_output_folder(out_dir: Path, manifest_name: str = MANIFEST, format_name: str = FORMAT_NAME,
                        markers: dict[str, Callable[[Path], bool]] | None = None, option: str = "--out") -> None:
    """Refuse to write into a folder that holds files tritool did not write, unless it is a tritool output
    folder of this kind (its manifest says `format_name`, or parts/ holds part records of a run that did
    not finish): pointed at ~ or a folder of someone's files, ingest would otherwise mix its shards in
    (and its cleanup would delete there). A missing or empty folder is fine; a file is refused.

    markers (outputs without a manifest, e.g. eval-recon's): file name -> whether that file is one tritool
    wrote; the folder is this kind's when it holds at least one marker and every marker it holds is tritool's
    (a user's metrics.json or index.html is never replaced). `option` names the flag in refusals."""
    from tritool.atomic import LOCK_NAME, is_tmp_name

    out_dir = Path(out_dir)
    if not out_dir.exists():
        if out_dir.is_symlink():
            raise TritoolError("is a dangling symlink", out_dir)
        return
    if not out_dir.is_dir():
        raise TritoolError("exists and is not a folder", out_dir)
    try:
        names = sorted(n for n in os.listdir(out_dir) if n != LOCK_NAME and not is_tmp_name(n))
    except OSError as e:
        raise TritoolError(f"cannot list the folder ({e.strerror or e})", out_dir) from None
    if not names:
        return
    if markers is not None:
        found = [n for n in markers if n in names]
        for n in found:
            if not markers[n](out_dir / n):
                raise TritoolError(f"was not written by {format_name}; not replacing it (choose a new or empty "
                                   f"{option})", out_dir / n)
        if found:
            return
    elif manifest_name in names:
        mpath = out_dir / manifest_name
        try:
            m = json.loads(mpath.read_bytes())
            fmt, merged = m.get("format"), "merged_from" in m.get("source", {})
        except (OSError, ValueError, RecursionError, AttributeError, TypeError):
            fmt, merged = None, False
        if fmt != format_name:
            raise TritoolError(f"{manifest_name} here is not a {format_name} manifest; not writing into this "
                               f"folder (choose a new or empty {option})", mpath)
        if merged:
            raise TritoolError("is the manifest of merge-manifests (its shards live in the part folders); "
                               f"write into a part folder or a new {option}", mpath)
        return
    parts = out_dir / PARTS
    if markers is None and PARTS in names and parts.is_dir() and any(_load_part(p) is not None
                                                                     for p in parts.glob("*.json")):
        return
    shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
    raise TritoolError(f"holds files tritool did not write ({shown}) and is not a {format_name} folder; "
                       f"choose a new or empty {option}", out_dir)


@contextlib.contextmanager
def output_folder(out_dir: Path, manifest_name: str = MANIFEST, format_name: str = FORMAT_NAME,
                  markers: dict[str, Callable[[Path], bool]] | None = None, option: str = "--out") -> Iterator[Path]:
    """The output folder of a resumable command (ingest, export-tokens), held for the block: checked
    (check_output_folder), created, locked against a second tritool process (atomic.lock_folder), cleared
    of the temp files a killed run left. If the block fails, an empty parts/ goes, and so does the folder
    if this call created it and nothing but the lock file is left in it."""
    from tritool.atomic import LOCK_NAME, lock_folder, remove_stale_tmp

    out_dir = Path(out_dir)
    check_output_folder(out_dir, manifest_name, format_name, markers, option)
    created = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TritoolError(f"cannot create the output folder ({e.strerror or e})", out_dir) from None
    with lock_folder(out_dir):
        try:
            check_output_folder(out_dir, manifest_name, format_name, markers, option)  # again: no one else writes now
            remove_stale_tmp(out_dir)
            remove_stale_tmp(out_dir / PARTS)
            yield out_dir
        except BaseException:
            parts = out_dir / PARTS
            if parts.is_dir() and not any(parts.iterdir()):
                parts.rmdir()
            if created and [p.name for p in out_dir.iterdir()] == [LOCK_NAME]:
                (out_dir / LOCK_NAME).unlink()  # still locked by this process: no one else is using it
                out_dir.rmdir()
            raise


def writes_output_folder(arg: str, manifest_name: str, format_name: str):
    """Decorator: the function's argument `arg` is an output folder held as by output_folder for the call."""
    import functools
    import inspect

    def decorate(fn):
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            with output_folder(sig.bind(*args, **kwargs).arguments[arg], manifest_name, format_name):
                return fn(*args, **kwargs)
        return wrapper
    return decorate


def write_part(out_dir: Path, record: dict, durable: bool = True) -> None:
    """Atomically (temp name + rename), compact JSON. durable=False leaves out the fsync: ingest fsyncs every
    unit's shards and part records together before the manifest (`sync_files`), not one unit at a time."""
    write_json_atomic(part_path(out_dir, record["unit"]), record, compact=True, fsync=durable)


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


# ------------------------------------------------------------------------------------------- manifest


def check_val_fraction(val_fraction) -> float:
    """--val-fraction is a fraction of the scenes: a number from 0 to 1 (at least one scene always trains)."""
    try:
        v = float(val_fraction)
    except (TypeError, ValueError):
        v = math.nan
    if isinstance(val_fraction, bool) or not (0 <= v <= 1):
        raise TritoolError(f"--val-fraction must be a number from 0 to 1, got {val_fraction!r}")
    return v


def assign_splits(scenes: list[str], val_fraction: float, val_scenes: list[str] | None) -> dict[str, str]:
    """Scene -> "train" | "val". Explicit `val_scenes` win; otherwise a stable hash order picks
    ceil(val_fraction * n) scenes (at least one when there are two or more), the same on every machine."""
    check_val_fraction(val_fraction)
    if val_scenes:
        unknown = sorted(set(val_scenes) - set(scenes))
        if unknown:
            raise TritoolError(f"--val-scenes names unknown scene(s) {unknown}; scenes are {sorted(scenes)}")
        return {s: ("val" if s in val_scenes else "train") for s in scenes}
    n_val = 0
    if len(scenes) >= 2 and val_fraction > 0:
        n_val = min(len(scenes) - 1, max(1, math.ceil(val_fraction * len(scenes))))
    order = sorted(scenes, key=lambda s: hashlib.sha1(s.encode()).hexdigest())
    val = set(order[:n_val])
    return {s: ("val" if s in val else "train") for s in scenes}


def rig_order_key(cam: dict) -> tuple:
    """Front-facing first: by |azimuth| of the optical axis in the ego frame (1 degree bins), then the
    wider field of view first (front wide before front tele), then the source's order."""
    from tritool.geometry.camera import fov_deg

    T = np.asarray(cam["T_ego_cam"]).reshape(4, 4)
    axis = T[:3, 2]
    az = abs(math.degrees(math.atan2(axis[1], axis[0])))
    hfov = fov_deg(np.asarray(cam["K"]).reshape(3, 3), cam["width"], cam["height"])[0]
    return (round(az), -round(hfov), cam.get("source_order", 0))


def facing(optical_axis_ego) -> str:
    """front / side / rear from the azimuth of the optical axis: side within 10 degrees of +-90 (Waymo's
    SIDE_LEFT/RIGHT look at 89-90 degrees and must not flip between front and rear on calibration noise)."""
    az = abs(math.degrees(math.atan2(optical_axis_ego[1], optical_axis_ego[0])))
    return "front" if az < 80 else "rear" if az > 100 else "side"


def rig_summary(frame: Frame) -> list[dict]:
    """Per-camera calibration summary of one frame, in the rig's stable order."""
    out = []
    for i, c in enumerate(frame.cameras):
        axis = np.asarray(c.T_ego_cam)[:3, 2]
        out.append(
            {
                "name": c.name,
                "width": int(c.width),
                "height": int(c.height),
                "K": np.asarray(c.K).reshape(-1).tolist(),
                "T_ego_cam": np.asarray(c.T_ego_cam).reshape(-1).tolist(),
                "distortion_model": c.distortion_model,
                "facing": facing(axis),
                "source_order": i,
            }
        )
    out.sort(key=rig_order_key)
    for c in out:
        c.pop("source_order")
    return out


def build_manifest(
    parts: list[dict],
    source: dict,
    command: str,
    val_fraction: float = 0.2,
    val_scenes: list[str] | None = None,
    skipped: list[dict] | None = None,
) -> dict:
    parts = sorted(parts, key=lambda p: p["unit"])
    scenes: dict[str, dict] = {}
    rig = None
    for p in parts:
        for s in p["scenes"]:
            if s["name"] in scenes:
                raise TritoolError(f"scene {s['name']!r} appears in two units ({p['unit']})")
            scenes[s["name"]] = dict(s)
        if p.get("rig"):
            names = [c["name"] for c in p["rig"]]
            if rig is None:
                rig = p["rig"]
            elif [c["name"] for c in rig] != names:
                raise TritoolError(f"unit {p['unit']} has cameras {names}, others have {[c['name'] for c in rig]}")
    split = assign_splits(sorted(scenes), val_fraction, val_scenes)
    for name, s in scenes.items():
        s["split"] = split[name]
    shards = [s for p in parts for s in p["shards"]]
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "tritool_version": __version__,
        "command": command,
        "source": source,
        "rig": rig or [],
        "scenes": [scenes[k] for k in sorted(scenes)],
        "splits": {
            "train": sorted(k for k, v in split.items() if v == "train"),
            "val": sorted(k for k, v in split.items() if v == "val"),
            "val_fraction": val_fraction,
            "val_scenes_given": sorted(val_scenes) if val_scenes else None,
        },
        "units": [p["unit"] for p in parts],
        "shards": shards,
        "totals": {
            "frames": sum(s["rows"] for s in shards),
            "shards": len(shards),
            "bytes": sum(s["bytes"] for s in shards),
        },
        "skipped": skipped or [],
    }


def write_manifest(out_dir: Path, manifest: dict) -> Path:
    p = Path(out_dir) / MANIFEST
    write_json_atomic(p, manifest, compact=True)  # one line: `python -m json.tool manifest.json` shows it
    return p


def manifest_hash(root: Path) -> str:
    return sha256_file(Path(root) / MANIFEST)


# --------------------------------------------------------------------------------------------- reader

# ShardSet(verify=None) checks each shard against its manifest sha256 before first reading it unless this
# is False (the CLIs' --no-verify sets it for the command).
VERIFY_SHARDS = True

@contextlib.contextmanager
def verifying_shards(enabled: bool = True) -> Iterator[None]:
    """ShardSets opened in the block without an explicit `verify` check their shards or not (the CLIs'
    --no-verify); the default comes back afterwards."""
    global VERIFY_SHARDS
    before, VERIFY_SHARDS = VERIFY_SHARDS, bool(enabled)
    try:
        yield
    finally:
        VERIFY_SHARDS = before


# Shards this process has checked: (real path, size, mtime_ns, inode, sha256). A shard is hashed once per
# process however many ShardSets open it (export-tokens opens one per scene); a changed file is hashed again.
_VERIFIED: set[tuple] = set()

MANIFEST_SCHEMA_FILE = Path(__file__).with_name("manifest.schema.json")  # = schemas/manifest.schema.json (tested)
_MANIFEST_VALIDATORS: dict[Path, object] = {}  # schema file -> its jsonschema validator
_VALID_MANIFESTS: dict[str, bool] = {}  # sha256 of manifest bytes (and schema) already validated in this process


def validate_manifest(manifest, where: Path, digest: str | None = None, schema_file: Path = MANIFEST_SCHEMA_FILE,
                      format_name: str = FORMAT_NAME) -> None:
    """The manifest against its schema (schemas/manifest.schema.json, or the token manifest's; jsonschema,
    Draft 2020-12): one line naming the first problem and where it is (e.g. `shards/0: 'file' is a required
    property`), instead of a KeyError somewhere later."""
    key = None if digest is None else f"{schema_file.name}:{digest}"
    if key is not None and key in _VALID_MANIFESTS:
        return
    import jsonschema

    if schema_file not in _MANIFEST_VALIDATORS:
        _MANIFEST_VALIDATORS[schema_file] = jsonschema.Draft202012Validator(json.loads(schema_file.read_text()))
    err = jsonschema.exceptions.best_match(_MANIFEST_VALIDATORS[schema_file].iter_errors(manifest))
    if err is not None:
        at = "/".join(str(p) for p in err.absolute_path) or "top level"
        message = " ".join(err.message.split())
        raise TritoolError(f"not a valid {format_name} manifest (schemas/{schema_file.name}) at {at}: "
                           f"{message[:160] + '...' if len(message) > 160 else message}", where)
    if key is not None:
        if len(_VALID_MANIFESTS) > 64:
            _VALID_MANIFESTS.clear()
        _VALID_MANIFESTS[key] = True


def relative_inside(name: str) -> bool:
    """A shard path a manifest may hold: relative, '/'-separated, without '..' (merged manifests name
    `part-1/x.arrow`), so joined to its folder it stays inside (symlinks are checked when it is opened)."""
    if not isinstance(name, str) or not name or "\\" in name or "\x00" in name or name.startswith("/"):
        return False
    parts = name.split("/")
    return all(p not in ("", ".", "..") for p in parts) and ":" not in parts[0]


def read_manifest(mpath: Path, format_name: str, format_version: int, schema_file: Path, kind: str = "shard") -> dict:
    """A manifest file (frame shards' or tokens'), checked as every reader checks one: JSON object, format and
    version, its schema, shard paths inside its folder (relative_inside), nothing listed twice
    (manifest_duplicates). One line naming the file and the first problem otherwise."""
    try:
        raw = mpath.read_bytes()
        manifest = json.loads(raw)
    except OSError as e:
        raise TritoolError(f"cannot read the manifest ({e.strerror or e})", mpath) from None
    except ValueError as e:  # bad JSON or bad UTF-8
        raise TritoolError(f"manifest is not valid JSON ({e})", mpath) from None
    except RecursionError:
        raise TritoolError("manifest is not valid JSON (nested too deeply)", mpath) from None
    if not isinstance(manifest, dict):
        raise TritoolError(f"manifest is JSON but not an object ({type(manifest).__name__})", mpath)
    if manifest.get("format") != format_name:
        raise TritoolError(f"not a {format_name} manifest", mpath)
    if manifest.get("format_version") != format_version:
        raise TritoolError(f"format version {manifest.get('format_version')} (this tritool reads {format_version})",
                           mpath)
    validate_manifest(manifest, mpath, hashlib.sha256(raw).hexdigest(), schema_file, format_name)
    for s in manifest["shards"]:
        if not relative_inside(s["file"]):
            raise TritoolError(f"manifest names {kind} {s['file']!r}, outside its folder ({kind} paths are "
                               "relative to the manifest's folder, without '..')", mpath)
    manifest_duplicates(manifest, mpath, kind)
    return manifest


def manifest_duplicates(manifest: dict, where: Path, kind: str = "shard") -> None:
    """A manifest (frame or token, schema-checked) lists each shard, scene and unit once: a shard listed
    twice, or two entries with one sha256 (the same bytes under two names), would feed its frames twice into
    training, scores or tokens. One line naming the first repeat."""
    def first_repeat(values):
        seen = set()
        for v in values:
            if v in seen:
                return v
            seen.add(v)
        return None

    shards = manifest["shards"]
    for what, values in ((f"{kind} file", [s["file"] for s in shards]),
                         (f"{kind} sha256", [s["sha256"] for s in shards]),
                         ("scene", [s["name"] for s in manifest.get("scenes", [])]),
                         ("unit", list(manifest.get("units", [])))):
        dup = first_repeat(values)
        if dup is not None:
            names = [s["file"] for s in shards if s["sha256"] == dup] if what.endswith("sha256") else []
            shown = f"{dup[:12]}... ({', '.join(names)})" if names else repr(dup)
            raise TritoolError(f"manifest lists {what} {shown} more than once: its frames would be read twice "
                               "(edited or merged by hand?)", where)


def unique_rows(refs: list, where: Path) -> list:
    """refs (RowRef-like: scene, frame_index, shard, batch) with no frame twice, else one line naming both rows:
    two shards holding the same frames (a copy or link under another name) would count them twice."""
    seen: dict[tuple, object] = {}
    for r in refs:
        key = (r.scene, r.frame_index)
        if key in seen:
            first = seen[key]
            raise TritoolError(f"frame {r.frame_index} of scene {r.scene!r} is in the shards twice (shard "
                               f"{first.shard} row {first.batch} and shard {r.shard} row {r.batch}; shards are numbered "
                               "in manifest order): its frames would be read twice", where)
        seen[key] = r
    return refs


def shard_file_problem(real_root: str, path: Path, entry: dict, verify: bool = True) -> str | None:
    """What is wrong with the shard at `path` against its manifest entry (`bytes`, `sha256`): outside the
    folder `real_root` (a resolved path) through a symlink, missing, not a regular file, other size, (verify)
    other sha256; or None. A shard is hashed once per process while its size, mtime and inode stay the same
    (_VERIFIED)."""
    real = os.path.realpath(path)
    if not real.startswith(real_root.rstrip(os.sep) + os.sep):
        return f"shard resolves to {real}, outside the shards folder"
    try:
        st = os.stat(real)
    except FileNotFoundError:
        return "shard listed in manifest is missing"
    except OSError as e:
        return f"cannot read shard ({e.strerror or e})"
    if not stat.S_ISREG(st.st_mode):
        return "shard is not a regular file"
    if st.st_size != entry["bytes"]:
        return f"shard is {st.st_size} bytes, the manifest says {entry['bytes']}"
    key = (real, st.st_size, st.st_mtime_ns, st.st_ino, entry["sha256"])
    if verify and key not in _VERIFIED:
        if sha256_file(Path(real)) != entry["sha256"]:
            return "sha256 does not match the manifest"
        _VERIFIED.add(key)
    return None


@dataclass(frozen=True)
class RowRef:
    """Where one frame lives: shard index in the manifest, batch (= row) within that shard."""

    shard: int
    batch: int
    scene: str
    frame_index: int


class ShardSet:
    """Streaming, memory-mapped access to a shards directory (no whole-shard loads).

    The manifest is checked on open (JSON, format and version, schemas/manifest.schema.json, shard paths
    inside the folder). With `verify` (default: VERIFY_SHARDS, on) every shard is checked against the size
    and sha256 its manifest records before its first read (once per process and shard; ~0.3 s per 500 MB
    shard, where decoding its JPEGs costs far more: benchmarks/shard_verify.py), so a corrupted shard is one
    line naming it rather than silent garbage in training or tokens. Rows that cannot be read (corrupt with
    --no-verify) are one line naming the shard and row."""

    def __init__(self, root: str | Path, verify: bool | None = None):
        self.root = Path(root)
        self.verify = VERIFY_SHARDS if verify is None else bool(verify)
        mpath = self.root / MANIFEST
        if not self.root.is_dir():
            raise TritoolError("not a directory", self.root)
        if not mpath.exists():
            raise TritoolError("no manifest.json (not a tritool shards directory, or ingest did not finish)", self.root)
        self.manifest = read_manifest(mpath, FORMAT_NAME, FORMAT_VERSION, MANIFEST_SCHEMA_FILE)
        self._real_root: str | None = None
        self._readers: dict[int, pa.ipc.RecordBatchFileReader] = {}
        self._refs: dict[int, list[RowRef]] = {}
        self._index: list[RowRef] | None = None

    # manifest views
    @property
    def rig(self) -> list[dict]:
        return self.manifest["rig"]

    @property
    def camera_names(self) -> list[str]:
        return [c["name"] for c in self.rig]

    def scenes(self, split: str | None = None) -> list[str]:
        return [s["name"] for s in self.manifest["scenes"] if split in (None, "all") or s["split"] == split]

    def shard_path(self, i: int) -> Path:
        return self.root / self.manifest["shards"][i]["file"]

    def shard_problem(self, i: int) -> str | None:
        """What is wrong with shard i against its manifest entry (missing, outside the folder through a
        symlink, other size, other sha256), or None. Hashes a shard only once per process while its
        size, mtime and inode stay the same."""
        if self._real_root is None:
            self._real_root = os.path.realpath(self.root)
        return shard_file_problem(self._real_root, self.shard_path(i), self.manifest["shards"][i])

    def _reader(self, i: int) -> pa.ipc.RecordBatchFileReader:
        if i not in self._readers:
            p = self.shard_path(i)
            if self._real_root is None:
                self._real_root = os.path.realpath(self.root)
            if not os.path.realpath(p).startswith(self._real_root.rstrip(os.sep) + os.sep):
                raise TritoolError("shard resolves to a file outside the shards folder (symlink?)", p)
            if not p.exists():
                raise TritoolError("shard listed in manifest is missing", p)
            if self.verify:
                problem = self.shard_problem(i)
                if problem is not None:
                    raise TritoolError(f"{problem}: corrupted or changed since ingest (`tritool inspect --validate` "
                                       "checks every shard; --no-verify skips this check)", p)
            try:
                reader = pa.ipc.open_file(pa.memory_map(str(p), "r"))
                same = reader.schema.equals(FRAME_SCHEMA)
            except (pa.ArrowException, OSError, UnicodeDecodeError, ValueError) as e:
                raise TritoolError(f"cannot open shard ({type(e).__name__}: {e})", p) from None
            if not same:
                raise TritoolError(f"shard's Arrow schema is not {FORMAT_NAME} version {FORMAT_VERSION} (corrupt, "
                                   "or not a frame shard)", p)
            self._readers[i] = reader
        return self._readers[i]

    def _corrupt(self, ref_shard: int, batch: int | None, e: Exception) -> TritoolError:
        where = f"{self.shard_path(ref_shard)}" + ("" if batch is None else f"#row{batch}")
        return TritoolError(f"cannot read row ({type(e).__name__}: {str(e)[:160]}); the shard is corrupt "
                            "(`tritool inspect --validate` lists what)", where)

    def _shard_refs(self, i: int) -> list[RowRef]:
        """Rows of shard i, reading only the small columns."""
        if i not in self._refs:
            r = self._reader(i)
            refs = []
            b = None
            try:
                for b in range(r.num_record_batches):
                    batch = r.get_batch(b).select(["scene", "frame_index"])
                    for scene, fi in zip(batch.column(0).to_pylist(), batch.column(1).to_pylist()):
                        refs.append(RowRef(i, b, scene, fi))
            except (pa.ArrowException, UnicodeDecodeError, KeyError, ValueError, OSError) as e:
                raise self._corrupt(i, b, e) from None
            self._refs[i] = refs
        return self._refs[i]

    def index(self) -> list[RowRef]:
        """Every row's location, reading only the small columns."""
        if self._index is None:
            self._index = unique_rows([r for i in range(len(self.manifest["shards"])) for r in self._shard_refs(i)],
                                      self.root / MANIFEST)
        return self._index

    def refs(self, split: str | None = None, scenes: list[str] | None = None) -> list[RowRef]:
        """Rows of these scenes (default: of the split), in shard order; only shards whose manifest entry
        lists one of them are opened (and verified)."""
        keep = set(scenes) if scenes is not None else set(self.scenes(split))
        shards = [i for i, s in enumerate(self.manifest["shards"]) if keep.intersection(s["scenes"])]
        return unique_rows([r for i in shards for r in self._shard_refs(i) if r.scene in keep], self.root / MANIFEST)

    def read_columns(self, ref: RowRef, columns: list[str]) -> dict:
        """Only some columns of a row (e.g. poses for trajectories) without touching the image bytes."""
        reader = self._reader(ref.shard)
        try:
            return reader.get_batch(ref.batch).select(columns).to_pylist()[0]
        except (pa.ArrowException, UnicodeDecodeError, ValueError, OSError) as e:
            raise self._corrupt(ref.shard, ref.batch, e) from None

    def read_row(self, ref: RowRef) -> dict:
        reader = self._reader(ref.shard)
        try:
            return reader.get_batch(ref.batch).to_pylist()[0]
        except (pa.ArrowException, UnicodeDecodeError, ValueError, OSError) as e:
            raise self._corrupt(ref.shard, ref.batch, e) from None

    def read_frame(self, ref: RowRef) -> Frame:
        return row_to_frame(self.read_row(ref), source_ref=f"{self.shard_path(ref.shard)}#row{ref.batch}")

    def iter_frames(self, split: str | None = None, scenes: list[str] | None = None) -> Iterator[Frame]:
        for ref in self.refs(split, scenes):
            yield self.read_frame(ref)

    def __getstate__(self):  # DataLoader workers reopen their own memory maps
        d = dict(self.__dict__)
        d["_readers"] = {}
        # What this process verified travels along, so spawned workers do not hash the same shards again.
        root = self._real_root or os.path.realpath(self.root)
        d["_verified_here"] = [k for k in _VERIFIED if k[0].startswith(root.rstrip(os.sep) + os.sep)]
        return d

    def __setstate__(self, d):
        _VERIFIED.update(tuple(k) for k in d.pop("_verified_here", []))
        self.__dict__.update(d)
