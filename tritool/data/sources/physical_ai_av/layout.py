"""Where a PhysicalAI-AV clip's files are: `features.csv` templates (or the defaults below), `clip_index.parquet`,
and bounded reads of Parquet tables, whether plain files or members of the chunk zips.

Facts (package docstring for the sources): the devkit (`physical_ai_av/dataset.py`) hard-codes no paths; it
reads `features.csv` (columns feature, directory, chunk_path, clip_files_in_zip), formats `chunk_path` with
`chunk_id` and each `clip_files_in_zip` value (a JSON object alias -> member) with `clip_id`, and maps a clip
to its chunk through `clip_index.parquet` (index clip_id, column chunk). The templates are untrusted text:
only `{chunk_id}` / `{chunk_id:04d}`-style and `{clip_id}` fields are accepted (no attribute access, no other
names), and the path they give must stay inside the dataset root.
"""

from __future__ import annotations

import io
import json
import os
import string
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from tritool.data.sources.files import check_source_file, open_source_file
from tritool.errors import TritoolError

# Tables (timestamps, egomotion, calibration) are small: a 20 s clip's egomotion is ~2,224 rows (~200 kB);
# one larger than this is refused before it is read (a zip member's header states its size).
MAX_TABLE_BYTES = 256 * 2**20
# The 7 cameras of the Hyperion 8 rig (feature names = folder names = camera_name values), in the order the
# dataset's documentation lists them.
CAMERAS = ("camera_front_wide_120fov", "camera_front_tele_30fov", "camera_cross_left_120fov",
           "camera_cross_right_120fov", "camera_rear_left_70fov", "camera_rear_right_70fov", "camera_rear_tele_30fov")


@dataclass(frozen=True)
class Feature:
    name: str
    directory: str
    chunk_path: str  # template with {chunk_id}
    members: dict  # alias -> member template with {clip_id} (zip features), else {}


def _default_features() -> dict[str, Feature]:
    """The layout seen in the dataset's own features.csv as third-party readers quote it (research notes a.4),
    used when a local copy has no features.csv."""
    out = {}
    for cam in CAMERAS:
        out[cam] = Feature(cam, "camera", f"camera/{cam}/{cam}.chunk_{{chunk_id:04d}}.zip",
                           {"video": f"{{clip_id}}.{cam}.mp4", "frame_timestamps": f"{{clip_id}}.{cam}.timestamps.parquet"})
    out["egomotion"] = Feature("egomotion", "labels", "labels/egomotion/egomotion.chunk_{chunk_id:04d}.zip",
                               {"egomotion": "{clip_id}.egomotion.parquet"})
    for kind in ("camera_intrinsics", "sensor_extrinsics"):
        out[kind] = Feature(kind, "calibration", f"calibration/{kind}/{kind}.chunk_{{chunk_id:04d}}.parquet", {})
    return out


def fill(template: str, where: str, **values) -> str:
    """str.format of a dataset template, refusing anything but plain `{name}` / `{name:spec}` fields of the
    given names (a template like `{clip_id.__class__}` reads attributes: refused)."""
    try:
        fields = [f for _, f, _, _ in string.Formatter().parse(template) if f is not None]
    except ValueError as e:
        raise TritoolError(f"bad path template {template!r} ({e})", where) from None
    bad = [f for f in fields if f not in values]
    if bad:
        raise TritoolError(f"path template {template!r} uses {bad}; only {sorted(values)} are allowed", where)
    try:
        return template.format(**values)
    except (ValueError, TypeError) as e:
        raise TritoolError(f"bad path template {template!r} ({e})", where) from None


def _relative(path: str, what: str, where: str) -> str:
    p = PurePosixPath(path)
    if not path or "\x00" in path or "\\" in path or p.is_absolute() or ".." in p.parts:
        raise TritoolError(f"{what} {path!r} is not a relative path inside the dataset", where)
    return path


class Layout:
    """A local copy of the dataset (the Hugging Face repo's root): features, clips and their chunks."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.features = self._read_features()
        self.clip_chunks, self.invalid_clips = self._read_clip_index()

    # ---------------------------------------------------------------------------------------- metadata
    def _read_features(self) -> dict[str, Feature]:
        path = self.root / "features.csv"
        if not path.exists():
            return _default_features()
        import pyarrow.csv as pacsv

        data = _read_file(path, "features.csv")
        try:
            t = pacsv.read_csv(io.BytesIO(data), convert_options=pacsv.ConvertOptions(
                column_types={k: "string" for k in ("feature", "directory", "chunk_path", "clip_files_in_zip")}))
        except Exception as e:  # pyarrow's ArrowInvalid for malformed CSV
            raise TritoolError(f"not a readable CSV file ({e})", path) from None
        need = ["feature", "directory", "chunk_path", "clip_files_in_zip"]
        missing = [c for c in need if c not in t.column_names]
        if missing:
            raise TritoolError(f"missing column(s) {missing} (has {t.column_names})", path)
        out = {}
        for i, row in enumerate(t.select(need).to_pylist()):
            where = f"{path} row {i + 1}"
            members = {}
            if row["clip_files_in_zip"]:
                try:
                    members = json.loads(row["clip_files_in_zip"])
                except json.JSONDecodeError as e:
                    raise TritoolError(f"clip_files_in_zip is not JSON ({e})", where) from None
                if not (isinstance(members, dict) and all(isinstance(v, str) for v in members.values())):
                    raise TritoolError("clip_files_in_zip must be a JSON object of member names", where)
            if not row["feature"] or not row["chunk_path"]:
                raise TritoolError("feature and chunk_path must not be empty", where)
            out[row["feature"]] = Feature(row["feature"], row["directory"] or "", row["chunk_path"], members)
        return out

    def _read_clip_index(self) -> tuple[dict[str, int], list[str]]:
        path = self.root / "clip_index.parquet"
        if not path.exists():
            raise TritoolError("no clip_index.parquet: not a PhysicalAI-AV copy (the dataset's root holds it)",
                               self.root)
        t = read_table(path, "clip_index.parquet", ["clip_id", "chunk"])
        ids, chunks = t.column("clip_id").to_pylist(), t.column("chunk").to_pylist()
        valid = t.column("clip_is_valid").to_pylist() if "clip_is_valid" in t.column_names else [True] * len(ids)
        out, invalid = {}, []
        for i, (clip, chunk, ok) in enumerate(zip(ids, chunks, valid)):
            if not isinstance(clip, str) or not clip or not isinstance(chunk, int) or chunk < 0:
                raise TritoolError(f"row {i}: clip_id {clip!r} / chunk {chunk!r} is not a name and a chunk number",
                                   path)
            if clip in out or clip in invalid:
                raise TritoolError(f"clip {clip!r} is listed twice", path)
            if ok is False:
                invalid.append(clip)
            else:
                out[clip] = int(chunk)
        return out, invalid

    def cameras(self) -> list[str]:
        """The camera features, in the dataset's documented order, then any others by name."""
        cams = [f for f, feat in self.features.items() if feat.directory == "camera"]
        return [c for c in CAMERAS if c in cams] + sorted(c for c in cams if c not in CAMERAS)

    # ---------------------------------------------------------------------------------------- paths
    def feature(self, name: str) -> Feature:
        if name not in self.features:
            raise TritoolError(f"features.csv has no feature {name!r}", self.root / "features.csv")
        return self.features[name]

    def chunk_file(self, feature: str, chunk: int) -> Path:
        f = self.feature(feature)
        rel = _relative(fill(f.chunk_path, str(self.root / "features.csv"), chunk_id=chunk), f"{feature} chunk path",
                        str(self.root / "features.csv"))
        return self.root / rel

    def member(self, feature: str, alias: str, clip: str) -> str:
        f = self.feature(feature)
        if alias not in f.members:
            raise TritoolError(f"feature {feature!r} lists no {alias!r} member", self.root / "features.csv")
        return _relative(fill(f.members[alias], str(self.root / "features.csv"), clip_id=clip),
                         f"{feature} member", str(self.root / "features.csv"))


# ------------------------------------------------------------------------------------------ reads


def _read_file(path: Path, what: str, max_bytes: int = MAX_TABLE_BYTES) -> bytes:
    try:
        with open_source_file(path, what) as f:
            size = os.fstat(f.fileno()).st_size
            if size > max_bytes:
                raise TritoolError(f"{what} is {size:,} bytes, over the {max_bytes:,} a table may have", path)
            data = f.read(size)
    except OSError as e:
        raise TritoolError(f"cannot read ({e.strerror or e})", path) from None
    return data


def _table_from(data: bytes, columns: list[str], where: str):
    import pyarrow.parquet as pq

    try:
        t = pq.read_table(io.BytesIO(data))
    except Exception as e:  # ArrowInvalid: not Parquet, corrupt footer or pages
        raise TritoolError(f"not a readable Parquet table ({type(e).__name__}: {e})", where) from None
    missing = [c for c in columns if c not in t.column_names]
    if missing:
        raise TritoolError(f"missing column(s) {missing} (has {t.column_names})", where)
    return t


def read_table(path: Path, what: str, columns: list[str]):
    """A Parquet file (at most MAX_TABLE_BYTES) as a pyarrow Table with `columns` present."""
    return _table_from(_read_file(path, what), columns, str(path))


class ChunkZip:
    """One chunk zip, opened once (through files.open_source_file): its members by name, read bounded or
    opened as a stream."""

    def __init__(self, path: Path, what: str):
        self.path = Path(path)
        try:
            self._file = open_source_file(self.path, what)
        except FileNotFoundError:
            raise TritoolError(f"{what} is missing", self.path) from None
        except OSError as e:
            raise TritoolError(f"cannot open ({e.strerror or e})", self.path) from None
        try:
            self._zip = zipfile.ZipFile(self._file)
        except (zipfile.BadZipFile, OSError, ValueError) as e:
            self._file.close()
            raise TritoolError(f"not a readable zip file ({e})", self.path) from None
        self._names = set(self._zip.namelist())

    def where(self, member: str) -> str:
        return f"{self.path}!{member}"

    def has(self, member: str) -> bool:
        return member in self._names

    def info(self, member: str) -> zipfile.ZipInfo:
        if member not in self._names:
            raise TritoolError("member missing from the chunk zip", self.where(member))
        return self._zip.getinfo(member)

    def read(self, member: str, max_bytes: int = MAX_TABLE_BYTES) -> bytes:
        info = self.info(member)
        if info.file_size > max_bytes:
            raise TritoolError(f"member is {info.file_size:,} bytes, over the {max_bytes:,} a table may have",
                               self.where(member))
        try:
            with self._zip.open(info) as f:
                return f.read(max_bytes + 1)  # zipfile stops at the size the header states and checks the CRC
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as e:
            raise TritoolError(f"corrupt zip member ({e})", self.where(member)) from None

    def open(self, member: str):
        """A seekable stream of the member (stored members seek in place; deflated ones re-inflate)."""
        try:
            return self._zip.open(self.info(member))
        except (zipfile.BadZipFile, OSError, ValueError, NotImplementedError) as e:
            raise TritoolError(f"corrupt zip member ({e})", self.where(member)) from None

    def table(self, member: str, columns: list[str]):
        return _table_from(self.read(member), columns, self.where(member))

    def close(self) -> None:
        self._zip.close()
        self._file.close()

    def __enter__(self) -> "ChunkZip":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_file(path: Path, what: str) -> None:
    try:
        check_source_file(path, what)
    except FileNotFoundError:
        raise TritoolError(f"{what} is missing", path) from None
    except OSError as e:
        raise TritoolError(f"cannot open ({e.strerror or e})", path) from None
