"""Part records: one completion record per work unit, `parts/<unit>.json`, written once its shards are in place.

A unit is the piece of work that can be redone on its own (a scene, a log file). A rerun skips every unit
whose part record exists and whose shards still match (read_part); shards of a unit without a part record
are overwritten (deterministic names), so a killed run never leaves duplicates. A part record that
outlives a crash without its shards fails the size or sha256 check and its unit is redone.

A part record carries the fingerprint of the run that made it and is reused only by a run with the same one
(read_part(fingerprint=), check_other_parts); fingerprint_difference names the option that differs, as the
job that made the fingerprint names its options (`labels`: e.g. ingest names a source option by its flag).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from tritool.atomic import write_json_atomic
from tritool.errors import TritoolError
from tritool.store.writer import safe_name, sha256_file

PARTS = "parts"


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


# How each fingerprint entry is named in a refusal unless the job's `labels` names it (ingest names its source
# options, `options.<name>`, by their flags); the rest: `--<key with dashes>`.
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


Labels = Callable[[str], "str | None"]  # a fingerprint key -> how a refusal names it (None: the default)


def _label(key: str, labels: Labels | None = None) -> str:
    named = labels(key) if labels is not None else None
    if named:
        return named
    name = key[len("options."):] if key.startswith("options.") else key
    return FINGERPRINT_LABELS.get(key, "--" + name.replace("_", "-"))


def _shown(v) -> str:
    text = json.dumps(v, sort_keys=True, default=str)
    return text if len(text) <= 80 else text[:77] + "..."


def fingerprint_difference(recorded, wanted: dict, ignore: tuple[str, ...] = (),
                           labels: Labels | None = None) -> str | None:
    """What differs between the fingerprint a part record carries and this run's, as one phrase naming the
    first differing option (None: the same) as `labels` names it. Values are compared as JSON (tuples = lists)."""
    if not isinstance(recorded, dict):
        return "it carries no fingerprint (written by an older tritool, or not by tritool)"
    old, new = _flat(json.loads(json.dumps(recorded, default=str))), _flat(json.loads(json.dumps(wanted, default=str)))
    first = {"format": 0, "source_format": 1, "source": 2, "shared_inputs": 4, "inputs": 5}  # the most telling first
    for key in sorted(set(old) | set(new), key=lambda k: (first.get(k, 3), k)):
        if key in ignore or old.get(key) == new.get(key):
            continue
        if key in ("inputs", "shared_inputs"):
            return f"its {_label(key)} changed since it was written"
        label = _label(key, labels)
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
              overwrite: bool = False, labels: Labels | None = None) -> dict | None:
    """The completion record of a unit, or None if it is missing, unreadable or its shards no longer match:
    same size, and (verify) same sha256. A record marked `shards_fsynced` was written only after its shards
    were on disk (ShardWriter.close_then), so after a crash it exists only if they are complete: their
    sizes are checked, not their hashes (re-hashing cost ~0.9 s per GB already ingested on every resume).

    fingerprint: what this run would put in the record (inputs, format, every option that changes the
    output; see jobs.ingest.unit_fingerprint). A record made differently is never reused: StaleOutput names
    the option that differs (as `labels` names it), or with `overwrite` the record and its shards are
    deleted and None returned (the unit is redone)."""
    p = part_path(out_dir, unit)
    if not p.exists():
        return None
    rec = _load_part(p)
    if rec is None:
        return None
    if fingerprint is not None:
        difference = _record_difference(rec, fingerprint, labels=labels)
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


def _record_difference(rec: dict, fingerprint: dict, ignore: tuple[str, ...] = (),
                       labels: Labels | None = None) -> str | None:
    """fingerprint_difference of a part record against this run's, worded as every refusal words it: a
    record made by another kind of run (other format, source or options) is "another run's output", one
    whose own source files changed says so."""
    difference = fingerprint_difference(rec.get("fingerprint"), fingerprint, ignore=("inputs", *ignore), labels=labels)
    if difference is not None:
        return f"this folder holds another run's output ({rec.get('unit')!r}: {difference})"
    return fingerprint_difference(rec.get("fingerprint"), fingerprint, ignore=ignore, labels=labels)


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


def check_other_parts(out_dir: Path, units: set[str], fingerprint: dict, overwrite: bool = False,
                      labels: Labels | None = None) -> int:
    """Part records in out_dir/parts of units other than `units` (this run's) must come from the same kind
    of run: same format, source and output options (their own inputs are not compared here: other units,
    e.g. of another --part; see jobs.ingest.earlier_records). Raises StaleOutput naming the first difference, or
    with `overwrite` deletes those records and their shards; returns how many were deleted. Unreadable
    records are left alone."""
    removed = 0
    for p, rec in other_parts(out_dir, units):
        if fingerprint_difference(rec.get("fingerprint"), fingerprint, ignore=("inputs",)) is None:
            continue
        if not overwrite:
            raise _stale(p, _record_difference(rec, fingerprint, labels=labels))
        remove_unit_files(out_dir, rec, p)
        removed += 1
    return removed


def write_part(out_dir: Path, record: dict, durable: bool = True) -> None:
    """Atomically (temp name + rename), compact JSON. durable=False leaves out the fsync: ingest fsyncs every
    unit's shards and part records together before the manifest (`sync_files`), not one unit at a time."""
    write_json_atomic(part_path(out_dir, record["unit"]), record, compact=True, fsync=durable)
