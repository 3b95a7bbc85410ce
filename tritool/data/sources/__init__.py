"""Source adapters: one subpackage per format, one interface (`Source` in base.py).

`FORMATS` maps a --format name to its adapter class (one subpackage per format); `open_source` picks one (or
detects it) and builds its options dataclass (options.py) from what the user gave.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.data.sources.options import SourceOptions
from tritool.errors import TritoolError


# --format name -> (module, adapter class): adding a dataset is one folder under sources/ and one line here.
FORMATS: dict[str, tuple[str, str]] = {
    "nuscenes": ("tritool.data.sources.nuscenes", "NuScenesSource"),
    "mcap": ("tritool.data.sources.mcap", "McapSource"),
    "waymo-v1": ("tritool.data.sources.waymo", "WaymoV1Source"),
    "waymo-v2": ("tritool.data.sources.waymo", "WaymoV2Source"),
    "physical-ai-av": ("tritool.data.sources.physical_ai_av", "PhysicalAIAVSource"),
    "dgp": ("tritool.data.sources.dgp", "DgpSource"),
}


def _registry() -> dict[str, type[Source]]:
    import importlib

    return {name: getattr(importlib.import_module(mod), cls) for name, (mod, cls) in FORMATS.items()}


def format_names() -> list[str]:
    return list(_registry())


def option_label(fmt, name: str) -> str:
    """How a refusal names option `name` of --format `fmt`: its CLI flag, else `--source-option name`
    (`--name` for a format not registered here, e.g. a test's)."""
    if fmt in FORMATS:
        options = _registry()[fmt].Options
        if name in {f.name for f in dataclasses.fields(options)}:
            return options.label(name)
    return "--" + str(name).replace("_", "-")


def open_source(path: str | Path, fmt: str = "auto", options: SourceOptions | Mapping[str, Any] | None = None, *,
                given_as: Mapping[str, str] | None = None) -> Source:
    """The adapter for `path` in --format `fmt` ("auto": detected). `options`: that format's options dataclass,
    or loose values by option name (CLI text, lists) it is built from; a name the format lacks is a one-line
    error naming it as `given_as` says (option name -> CLI flag)."""
    path = Path(path)
    if not path.exists():
        raise TritoolError("no such file or directory", path)
    reg = _registry()
    if fmt == "auto":
        found = [name for name, cls in reg.items() if cls.detect(path)]
        if not found:
            raise TritoolError(f"cannot tell the layout (tried {', '.join(reg)}); pass --format", path)
        if len(found) > 1:
            raise TritoolError(f"ambiguous layout: looks like {found}; pass --format", path)
        fmt = found[0]
    if fmt not in reg:
        raise TritoolError(f"unknown --format {fmt!r}; choose from auto, {', '.join(reg)}")
    cls = reg[fmt]
    if not isinstance(options, SourceOptions):
        options = cls.Options.from_values(options or {}, fmt, given_as)
    return cls(path, options)


__all__ = ["BadRecord", "FORMATS", "Source", "SourceOptions", "Unit", "format_names", "open_source"]
