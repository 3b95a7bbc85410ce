"""The one interface every source adapter implements.

An adapter splits its input into independent `Unit`s (a scene, a log file) and yields `Frame`s for a
unit, already in tritool conventions (SPEC §1: ego x fwd/y left/z up, OpenCV cameras, T_ego_cam,
T_world_ego, int64 ns). A record it cannot use but can step over is yielded as a `BadRecord`; the
ingest engine fails on it, or counts and reports it under --skip-bad. Anything fatal raises TritoolError.
Adapters must be picklable (ingest --workers sends them to other processes).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Iterator

from tritool.data.frame import Frame


@dataclass(frozen=True)
class Unit:
    id: str  # deterministic, unique within the source; names the shard files
    scenes: tuple[str, ...] = ()
    files: tuple[str, ...] = ()  # source files this unit reads (bytes counted by benchmarks)
    info: dict = field(default_factory=dict, compare=False, hash=False)


@dataclass
class BadRecord:
    where: str
    reason: str


class Source:
    format: ClassVar[str] = "?"
    # Options that only choose which units to read, not what a unit's shards hold: left out of
    # output_options, so `--scenes a` then `--scenes a,b` into one --out resumes a.
    selection_options: ClassVar[tuple[str, ...]] = ("scenes", "segments")

    def __new__(cls, *args, **kwargs):
        self = super().__new__(cls)
        self._opened_with = (args, kwargs)  # output_options() reads them (every adapter, whatever its __init__)
        return self

    def __init__(self, path: Path, **options):
        self.path = Path(path)
        self.options = options

    def output_options(self) -> dict:
        """The options this source was opened with, defaults filled in (its __init__'s signature), less the
        path and selection_options: what ingest's part-record fingerprint compares, so a rerun with other
        options (e.g. --cameras) never reuses units made with the old ones. JSON-normalised."""
        import inspect
        import json

        args, kwargs = getattr(self, "_opened_with", ((), {}))
        sig = inspect.signature(type(self).__init__)
        try:
            bound = sig.bind(self, *args, **kwargs)
        except TypeError:  # not how __init__ was called: keep what was given
            return json.loads(json.dumps({"args": list(args), **kwargs}, sort_keys=True, default=str))
        bound.apply_defaults()
        out = {}
        for name, value in bound.arguments.items():
            kind = sig.parameters[name].kind
            if kind is inspect.Parameter.VAR_KEYWORD:
                out.update(value)
            elif kind is not inspect.Parameter.VAR_POSITIONAL and name not in ("self", "path"):
                out[name] = value
        out = {k: v for k, v in out.items() if k not in self.selection_options}
        return json.loads(json.dumps(out, sort_keys=True, default=str))

    def input_files(self, unit: Unit) -> list[str]:
        """The files reading `unit` depends on (ingest's fingerprint stats them): the unit's own files, or
        the source itself when it is one file."""
        files = [str(f) for f in unit.files]
        if not files and self.path.is_file():
            files.append(str(self.path))
        return files

    def shared_input_files(self) -> list[str]:
        """Files every unit reads besides its own (e.g. nuScenes tables): stat'd once per ingest."""
        return []

    @classmethod
    def detect(cls, path: Path) -> bool:
        """True when `path` looks like this layout (cheap: file names, magic bytes)."""
        raise NotImplementedError

    def units(self) -> list[Unit]:
        """Independent pieces of work, sorted deterministically."""
        raise NotImplementedError

    def frames(self, unit: Unit) -> Iterator[Frame | BadRecord]:
        raise NotImplementedError

    def describe(self) -> dict:
        """What goes in the manifest's `source` entry."""
        return {"format": self.format, "path": str(self.path)}

    def unit_report(self, unit: Unit) -> dict | None:
        """What the adapter counted while reading `unit` in this process (images used, dropped, unpaired;
        ignored topics), or None. Ingest keeps it in the unit's part record, so the manifest reports every
        unit whichever worker process read it, and also the units a rerun skipped."""
        return None
