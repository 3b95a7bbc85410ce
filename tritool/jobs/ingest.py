"""The ingest job: a Source's units -> frame shards + part records -> manifest (written last).

Resumable (finished units are skipped), parallel over units (--workers), partitionable (--part K/N
takes every N-th unit, so N machines share one dataset; `merge_manifests` joins them), or spread over a Ray
cluster (--engine ray: each unit a Ray task running the same `run_unit`, tritool/jobs/ray_units.py). The
resumable-output machinery (shard writer, part records, output folder) is `tritool.store`'s, the units and
their runners `tritool.jobs.units` / `runner`'s; what is left here is what ingest alone does with frames.

A rerun reuses a unit only if its part record's fingerprint (unit_fingerprint: the unit's source files'
sizes and modification times, the source's format, path and options, every ingest option that changes
the shards, the shard format version) equals this run's; otherwise it is refused with the option that
differs, or redone with `overwrite`. The output folder is locked for the whole run (a second writer
fails at once) and must be new, empty, or a tritool shards folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import sys
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from tritool.atomic import lock_folder
from tritool.data.frame import Frame
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.data.schema import FORMAT_NAME, FORMAT_VERSION, FrameShardWriter
from tritool.data.frame_shards import (
    MANIFEST,
    ShardSet,
    build_manifest,
    check_val_fraction,
    relative_inside,
    rig_summary,
    write_manifest,
)
from tritool.data.sources import BadRecord, Source, Unit, option_label
from tritool.data.validate import frame_problems
from tritool.errors import TritoolError, printable, require_utf8
from tritool.jobs.ray_units import require_absolute
from tritool.jobs.runner import check_engine, unit_runner
from tritool.jobs.units import select_part
from tritool.store.folder import clear_stale_tmp, output_folder
from tritool.store.parts import (
    StaleOutput,
    check_other_parts,
    fingerprint_difference,
    other_parts,
    part_path,
    read_part,
    remove_unit_files,
    write_part,
)
from tritool.store.writer import DEFAULT_MAX_SHARD_BYTES, cannot_write, sync_files


@dataclass
class IngestOptions:
    workers: int = 1
    part: tuple[int, int] = (1, 1)  # K/N, 1-based K
    skip_bad: bool = False
    max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES
    val_fraction: float = 0.2
    val_scenes: list[str] | None = None
    max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS  # larger images (and depth PNGs) are bad records
    overwrite: bool = False  # redo units whose part record another run (other inputs/options) made
    engine: str = "local"  # local: this machine's processes (--workers) | ray: one Ray task per unit
    ray_address: str | None = None  # --engine ray: None starts a local cluster; "auto"; "ray://host:10001"
    cpus_per_unit: float = 1.0  # --engine ray: CPUs Ray reserves for each unit's task
    command: str = field(default_factory=lambda: shlex.join(["tritool", *sys.argv[1:]]))

    def __post_init__(self):  # refused before any output, naming the CLI option
        check_engine(self.engine, self.cpus_per_unit, "--cpus-per-unit")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise TritoolError(f"--workers must be 1 or more, got {self.workers!r}")
        if isinstance(self.max_shard_bytes, bool) or not isinstance(self.max_shard_bytes, int) \
                or self.max_shard_bytes < 1:
            raise TritoolError(f"--max-shard-mb must be positive, got {self.max_shard_bytes / 2**20:g} MB")
        if isinstance(self.max_image_pixels, bool) or not isinstance(self.max_image_pixels, int) \
                or self.max_image_pixels < 1:
            raise TritoolError(f"--max-image-pixels must be positive, got {self.max_image_pixels!r}")
        check_val_fraction(self.val_fraction)


def run_fingerprint(source: Source, opts: IngestOptions) -> dict:
    """What every unit's shards depend on besides its own files: the shard format, the source's format,
    resolved path and options (SourceOptions.fingerprint: all but the selection options), and the ingest options
    that change the shards.
    Split options (--val-scenes, --val-fraction) only change the manifest, which every run rewrites; --part
    and --workers change which process writes a unit, not what it holds."""
    return {
        "format": f"{FORMAT_NAME}/{FORMAT_VERSION}",
        "source_format": source.format,
        "source": os.path.realpath(source.path),
        "options": source.options.fingerprint(),
        "skip_bad": bool(opts.skip_bad),
        "max_shard_bytes": int(opts.max_shard_bytes),
        "max_image_pixels": int(opts.max_image_pixels),
        "shared_inputs": files_digest(source, source.shared_input_files()),
    }


def fingerprint_labels(source: Source):
    """How a refusal names a fingerprint entry of this source's runs: a source option by its flag
    (data.sources.option_label); the rest as tritool.store.parts names them."""
    def label(key: str) -> str | None:
        return option_label(source.format, key[len("options."):]) if key.startswith("options.") else None
    return label


def inputs_digest(source: Source, unit: Unit) -> str:
    """files_digest of the files the unit reads (Source.input_files)."""
    return files_digest(source, source.input_files(unit))


def input_names(source: Source, files) -> list[str]:
    """The names files_digest hashes, in its order: paths relative to the source, else absolute. A part
    record keeps them (`input_files`), so a later run that does not list its unit (other --scenes) can still
    tell whether those files changed (names_digest)."""
    root = str(source.path).rstrip(os.sep) + os.sep
    return [f[len(root):] if f.startswith(root) else os.path.abspath(f) for f in sorted(str(p) for p in files)]


def files_digest(source: Source, files) -> str:
    """sha256 over (path relative to the source, size, mtime in ns) of `files`: a changed, replaced or
    removed source file changes it. Stat, not content: a resume must not cost a second read of the data."""
    return names_digest(source, input_names(source, files))


def names_digest(source: Source, names: list[str]) -> str:
    """files_digest of the files `input_names` named (relative to the source, or absolute). Only stats them:
    names from a part record (untrusted) are never opened."""
    h = hashlib.sha256()
    for name in names:
        try:
            st = os.stat(name if os.path.isabs(name) else os.path.join(source.path, name))
            stamp = f"{st.st_size} {st.st_mtime_ns}"
        except (OSError, ValueError):  # ValueError: a NUL in a recorded name
            stamp = "missing"
        h.update(f"{name}\0{stamp}\n".encode(errors="surrogateescape"))
    return h.hexdigest()


def unit_fingerprint(source: Source, unit: Unit, opts: IngestOptions, run: dict | None = None) -> dict:
    """The fingerprint a unit's part record carries (and a rerun compares): run_fingerprint + its inputs."""
    return {**(run if run is not None else run_fingerprint(source, opts)), "inputs": inputs_digest(source, unit)}


def ingest_unit_behind(source: Source, unit: Unit, out_dir: Path, skip_bad: bool, max_shard_bytes: int,
                       fsync_first: bool = True, fingerprint: dict | None = None,
                       max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> Future:
    """Write one unit's shards and its part record, returning once every frame is read and checked: the
    unit's writer thread finishes its shards and then writes the part record, while the caller starts on
    the next unit. The future holds the part record (carrying `fingerprint`), or the error (the unit's
    files removed). Errors in reading or checking frames are raised here, after removing what the unit
    wrote. fsync_first: the shards reach the disk before the part record is
    written, which marks it `shards_fsynced` (a resume then need not re-hash them); worth it where the
    wait is hidden behind the next units (one process), not in pool workers, which return finished
    records (MCAP benchmark, 2 workers: 540 -> 430-495 MB/s with it)."""
    source.max_image_pixels = max_image_pixels  # bounds what an adapter decodes itself (video frames)
    writer = FrameShardWriter(out_dir, unit.id, max_shard_bytes)
    scenes: dict[str, dict] = {}
    skipped: list[dict] = []
    rig = None
    last_ts: dict[str, int] = {}
    try:
        for item in source.frames(unit):
            if isinstance(item, BadRecord):
                if not skip_bad:
                    raise TritoolError(item.reason, item.where)
                skipped.append({"where": item.where, "reason": item.reason})
                continue
            frame: Frame = item
            problems = frame_problems(frame, max_pixels=max_image_pixels)
            ts_prev = last_ts.get(frame.scene)
            if ts_prev is not None and frame.timestamp_ns <= ts_prev:
                problems.append(f"timestamp {frame.timestamp_ns} not after previous frame's {ts_prev}")
            if not problems:
                if rig is None:  # the unit's rig (and its camera order) is its first good frame's
                    rig = rig_summary(frame)
                    order = {c["name"]: i for i, c in enumerate(rig)}
                elif sorted(c.name for c in frame.cameras) != sorted(order):
                    problems.append(
                        f"cameras {[c.name for c in frame.cameras]} differ from the unit's {[c['name'] for c in rig]}"
                    )
            if problems:
                where = frame.source_ref or f"{unit.id} frame {frame.frame_index}"
                if not skip_bad:
                    raise TritoolError("; ".join(problems), where)
                skipped.append({"where": where, "reason": "; ".join(problems)})
                continue
            frame.cameras.sort(key=lambda c: order[c.name])
            writer.write(frame)
            last_ts[frame.scene] = frame.timestamp_ns
            s = scenes.setdefault(frame.scene, {"name": frame.scene, "frames": 0, "t_start_ns": frame.timestamp_ns})
            s["frames"] += 1
            s["t_end_ns"] = frame.timestamp_ns
        if not writer.rows and not skip_bad:
            raise TritoolError(f"unit {unit.id} produced no frames", source.path)
        report = source.unit_report(unit)
        inputs = input_names(source, source.input_files(unit))
    except BaseException:
        writer.abort()
        raise

    def write_record(shards: list[dict]) -> dict:  # in the writer's thread, once the shards are on disk
        record = {"unit": unit.id, "shards": shards, "scenes": list(scenes.values()), "rig": rig, "skipped": skipped}
        if fingerprint is not None:
            record["fingerprint"] = fingerprint
            record["input_files"] = inputs  # what fingerprint["inputs"] hashed (earlier_records re-checks them)
        if fsync_first:
            record["shards_fsynced"] = True
        if report is not None:
            record["source_report"] = report
        # The record itself is not fsynced: one lost in a crash only means the unit is redone; ingest()
        # fsyncs all shards and parts before the manifest.
        try:
            write_part(out_dir, record, durable=False)
        except OSError as e:
            raise cannot_write(e, part_path(out_dir, unit.id)) from None
        return record

    return writer.close_then(write_record, fsync_first)


def _ingest_unit_worker(source: Source, args) -> Future:
    return ingest_unit_behind(source, *args)


def ingest(
    source: Source,
    out_dir: Path,
    opts: IngestOptions,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Run the whole ingest; returns the manifest (also written to out_dir/manifest.json)."""
    out_dir = Path(out_dir)
    units = source.units()
    if not units:
        raise TritoolError(f"found nothing to ingest as {source.format}", source.path)
    ids = [u.id for u in units]
    if len(set(ids)) != len(ids):
        raise TritoolError(f"source yields duplicate unit ids: {ids}", source.path)
    for u in units:  # names become shard file names and Arrow strings: UTF-8 only, refused before any output
        for name in (u.id, *u.scenes, *map(str, u.files)):
            require_utf8(name, f"name '{printable(name)}'", u.files[0] if u.files else source.path)
    mine = select_part(units, opts.part)
    if opts.engine == "ray":
        require_absolute(opts.ray_address, SOURCE=source.path, **{"--out": out_dir})
    run = run_fingerprint(source, opts)
    labels = fingerprint_labels(source)
    with unit_runner(opts.engine, opts.ray_address, num_cpus=opts.cpus_per_unit) as runner, \
            output_folder(out_dir, MANIFEST, FORMAT_NAME):
        # Finished units keep their part records if this fails (a rerun resumes); nothing else is left.
        check_other_parts(out_dir, {u.id for u in mine}, run, opts.overwrite, labels=labels)
        earlier = earlier_records(source, out_dir, units, {u.id for u in mine}, run, opts.overwrite)
        check_val_scenes(opts.val_scenes, mine, earlier, source.path)
        fingerprints = {u.id: unit_fingerprint(source, u, opts, run) for u in mine}
        # A Ray task fsyncs its own shards before its part record, as one local process does: on a shared
        # file system the driver's fsync would not flush another node's writes.
        records = runner(mine, lambda u: read_part(out_dir, u.id, fingerprint=fingerprints[u.id],
                                                   overwrite=opts.overwrite, labels=labels),
                         _ingest_unit_worker,
                         lambda u: (u, out_dir, opts.skip_bad, opts.max_shard_bytes,
                                    opts.workers <= 1 or opts.engine == "ray", fingerprints[u.id],
                                    opts.max_image_pixels),
                         opts.workers, progress,
                         shared=source)
        return _finish_ingest(source, out_dir, opts, mine, records, earlier)


def earlier_records(source: Source, out_dir: Path, units: list[Unit], mine: set[str], run: dict,
                    overwrite: bool = False) -> list[dict]:
    """The finished units that earlier runs left in out_dir (another --part, other --scenes) and that are
    still valid, for the manifest to list beside this run's: a manifest never forgets finished work.

    Each such part record was made by the same kind of run (check_other_parts, called first); its own
    source files must be unchanged: checked against the unit's files when this source lists the unit, else
    against the files its record names (`input_files`). One made from changed files is refused as stale
    (StaleOutput naming the file; with `overwrite` deleted), one that names no files (an older tritool)
    and that this run does not list cannot be checked and is refused too (`overwrite` deletes it). A record
    whose shards are missing or resized is not finished work: left out (the run of its part redoes it)."""
    by_id = {u.id: u for u in units}
    found = []
    for p, rec in other_parts(out_dir, mine):
        unit_id = rec.get("unit")
        if not isinstance(unit_id, str) or p != part_path(out_dir, unit_id):
            continue  # not where tritool writes that unit's record: not a unit of this folder
        names = rec.get("input_files")
        if unit_id in by_id:
            inputs = inputs_digest(source, by_id[unit_id])
        elif isinstance(names, list) and all(isinstance(n, str) for n in names):
            inputs = names_digest(source, names)
        elif overwrite:
            remove_unit_files(out_dir, rec, p)
            continue
        else:
            raise StaleOutput(f"this folder holds unit {printable(unit_id)!r} of an earlier run that this run does "
                              "not select, and its record names no source files (written by an older tritool), so "
                              "it cannot be checked for the manifest; rerun selecting it, use another --out, or pass "
                              "--overwrite to delete it", p)
        difference = fingerprint_difference(rec.get("fingerprint"), {**run, "inputs": inputs},
                                            labels=fingerprint_labels(source))
        if difference is not None:  # its inputs: check_other_parts refused any other difference
            if overwrite:
                remove_unit_files(out_dir, rec, p)
                continue
            raise StaleOutput(f"unit {printable(unit_id)!r} of an earlier run: {difference}; this run does not ingest "
                              "it: rerun the command that made it (its --part / --scenes), use another --out, or pass "
                              "--overwrite to delete it", p)
        rec = read_part(out_dir, unit_id)  # its shards still there at their sizes (hashed unless fsynced first)
        if rec is not None:
            found.append(rec)
    return found


def check_val_scenes(val_scenes: list[str] | None, units: list[Unit], earlier: list[dict], where) -> None:
    """--val-scenes against the scenes the manifest will hold (this run's units' and those of the earlier
    runs' units it keeps), before anything is written. Sources whose units do not know their scenes before
    reading them (Waymo v1) are checked when the manifest is built."""
    if not val_scenes or not all(u.scenes for u in units):
        return
    known = {s for u in units for s in u.scenes} | {s.get("name") for r in earlier for s in r.get("scenes", [])
                                                     if isinstance(s, dict)}
    unknown = sorted(set(val_scenes) - known)
    if unknown:
        raise TritoolError(f"--val-scenes names unknown scene(s) {unknown}; scenes are {sorted(known)}", where)


def _finish_ingest(source: Source, out_dir: Path, opts: IngestOptions, mine: list[Unit], records: dict,
                   earlier: list[dict] = ()) -> dict:
    parts = [records[u.id] for u in mine]
    # Every unit is done, so no one writes here now: a temp file left is a killed try's (a Ray task retried).
    clear_stale_tmp(out_dir)
    # Everything the manifest names reaches the disk before the manifest does (earlier runs synced theirs).
    sync_files([out_dir / s["file"] for p in parts for s in p["shards"]] + [part_path(out_dir, u.id) for u in mine])
    parts += list(earlier)
    skipped = [s for p in parts for s in p.get("skipped", [])]
    if not any(p["shards"] for p in parts):
        raise TritoolError(f"no usable frames ({len(skipped)} skipped)", source.path)
    described = source.describe()
    reports = {p["unit"]: p["source_report"] for p in parts if p.get("source_report") is not None}
    if reports:  # from the part records: units read by other worker processes, or by an earlier run
        described["units"] = reports
    manifest = build_manifest(
        parts,
        source={**described, "part": f"{opts.part[0]}/{opts.part[1]}"},
        command=opts.command,
        val_fraction=opts.val_fraction,
        val_scenes=opts.val_scenes,
        skipped=skipped,
    )
    write_manifest(out_dir, manifest)
    return manifest


def merge_manifests(dirs: list[Path], out_dir: Path, command: str, val_fraction: float = 0.2,
                    val_scenes: list[str] | None = None) -> dict:
    """Join manifests of --part runs into out_dir/manifest.json. The part folders must lie inside out_dir
    (e.g. ALL/part-1 ... ALL/part-N --out ALL): shard paths in the result are relative to out_dir and, like
    every manifest's, stay inside its folder (a reader refuses any other).

    Like ingest's, the merged manifest never forgets finished work: replacing an earlier merge's manifest,
    it keeps the part folders that one joined and `dirs` does not name, as long as they still hold a
    manifest (delete a folder to drop it)."""
    out_dir = Path(out_dir)
    check_val_fraction(val_fraction)
    check_output_folder_for_merge(out_dir, dirs)
    out_dir.mkdir(parents=True, exist_ok=True)
    real_out = os.path.realpath(out_dir)
    with lock_folder(out_dir, "merged folder"):
        parts, sources, folders = [], [], []
        kept = earlier_merge_folders(out_dir, dirs)
        for d in [*dirs, *kept]:
            mpath = Path(d) / MANIFEST
            if not mpath.exists():
                raise TritoolError("no manifest.json", d)
            real = os.path.realpath(d)
            rel = os.path.relpath(real, real_out)
            if rel != "." and not relative_inside(rel.replace(os.sep, "/")):
                raise TritoolError(f"is not inside --out {out_dir}: the merged manifest names shards relative to "
                                   "its own folder, so put the part folders inside it (merge-manifests ALL/part-* "
                                   "--out ALL)", d)
            m = ShardSet(d, verify=False).manifest  # checked: JSON, schema, shard paths inside d
            sources.append(m["source"])
            folders.append(rel.replace(os.sep, "/"))
            for unit in m["units"]:
                rec = read_part(Path(d), unit, verify=False)
                if rec is None:
                    raise TritoolError(f"part record for unit {unit} missing or stale", d)
                for s in rec["shards"]:
                    s["file"] = s["file"] if rel == "." else f"{rel.replace(os.sep, '/')}/{s['file']}"
                parts.append(rec)
        seen = set()
        for p in parts:
            if p["unit"] in seen:
                raise TritoolError(f"unit {p['unit']} is in more than one input (overlapping --part runs?)")
            seen.add(p["unit"])
        skipped = [s for p in parts for s in p.get("skipped", [])]
        manifest = build_manifest(parts, {"merged_from": sources, "merged_folders": folders,
                                          "kept_from_earlier_merge": folders[len(dirs):]},
                                  command, val_fraction, val_scenes, skipped)
        write_manifest(out_dir, manifest)
    return manifest


def earlier_merge_folders(out_dir: Path, dirs: list[Path]) -> list[Path]:
    """The part folders that the merged manifest now in out_dir joined, `dirs` does not name, and that still
    hold a manifest (their shards' folders, as that manifest names them relative to out_dir)."""
    mpath = Path(out_dir) / MANIFEST
    if not mpath.exists():
        return []
    try:
        m = ShardSet(out_dir, verify=False).manifest  # checked: schema, shard paths inside out_dir
    except TritoolError:  # unreadable: replaced; its part folders keep their own manifests
        return []
    if "merged_from" not in m.get("source", {}):
        return []
    given = {os.path.realpath(d) for d in dirs}
    folders = sorted({s["file"].rsplit("/", 1)[0] for s in m["shards"] if "/" in s["file"]})
    return [Path(out_dir) / f for f in folders
            if os.path.realpath(Path(out_dir) / f) not in given and (Path(out_dir) / f / MANIFEST).is_file()]


def check_output_folder_for_merge(out_dir: Path, dirs: list[Path]) -> None:
    """merge-manifests writes one file, out_dir/manifest.json: it may replace an earlier merge's, never
    anything else (a user's manifest.json, or the manifest of an ingest into out_dir itself)."""
    mpath = Path(out_dir) / MANIFEST
    if Path(out_dir).exists() and not Path(out_dir).is_dir():
        raise TritoolError("exists and is not a folder", out_dir)
    if not mpath.exists():
        return
    try:
        m = json.loads(mpath.read_bytes())
        merged = m.get("format") == FORMAT_NAME and "merged_from" in m.get("source", {})
    except (OSError, ValueError, RecursionError, AttributeError, TypeError):
        merged = False
    if not merged and os.path.realpath(out_dir) not in {os.path.realpath(d) for d in dirs}:
        raise TritoolError("is not the manifest of an earlier merge-manifests; not replacing it (choose another "
                           "--out)", mpath)
