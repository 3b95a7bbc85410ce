"""The one interface every source adapter implements.

An adapter splits its input into independent `Unit`s (a scene, a log file) and yields `Frame`s for a
unit, already in tritool conventions (SPEC §1: ego x fwd/y left/z up, OpenCV cameras, T_ego_cam,
T_world_ego, int64 ns). A record it cannot use but can step over is yielded as a `BadRecord`; the
ingest engine fails on it, or counts and reports it under --skip-bad. Anything fatal raises TritoolError.
Adapters must be picklable (ingest --workers sends them to other processes). Each has one options dataclass
(`Options`, a SourceOptions: typed, frozen; options.py) that the CLI builds through `open_source`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Iterator

from tritool.data.frame import Frame
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.data.sources.options import SourceOptions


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
    """Subclasses set `format` and `Options` (their options dataclass) and read `self.options`."""

    format: ClassVar[str] = "?"
    Options: ClassVar[type[SourceOptions]] = SourceOptions
    # ingest's --max-image-pixels, which the engine sets before reading a unit: an adapter that decodes
    # (video frames) refuses a larger stream before its first decode, as images.py does for encoded images.
    max_image_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS

    def __init__(self, path: Path, options: SourceOptions | None = None):
        if options is None:
            options = self.Options()
        elif type(options) is not self.Options:
            raise TypeError(f"{type(self).__name__} takes {self.Options.__name__}, not {type(options).__name__}")
        self.path = Path(path)
        self.options = options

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
