"""Frame shards: the manifest of a shards directory and its reader `ShardSet`.

Layout of a shards directory:
    <unit>-00000.arrow ...   Arrow IPC *file* format, one record batch per frame (random access, mmap)
    parts/<unit>.json        written atomically once all of a unit's shards are renamed into place
    manifest.json            written last, from the part records (see schemas/manifest.schema.json)

Writing them (shards, part records, fingerprints, the output folder's rules and lock, units) is
`tritool.store`'s, shared with export-tokens; the manifest is written only after every shard and part
record it names was fsynced (`store.writer.sync_files`), and is fsynced itself.

Untrusted folders: ShardSet validates the manifest (schema, shard paths inside the folder) and checks each
shard's size and sha256 before its first read.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa

from tritool import __version__
from tritool.atomic import write_json_atomic
from tritool.data.frame import Frame
from tritool.data.schema import FORMAT_NAME, FORMAT_VERSION, FRAME_SCHEMA, row_to_frame
from tritool.errors import TritoolError
from tritool.store.writer import sha256_file

MANIFEST = "manifest.json"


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
