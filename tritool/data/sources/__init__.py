"""Source adapters: one small module per layout, one interface (`Source` in base.py).

`SOURCES` maps a --format name to its adapter class; `open_source` picks one (or detects it).
"""

from __future__ import annotations

from pathlib import Path

from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.errors import TritoolError


# --format name -> (module, adapter class): adding a dataset is one folder under sources/ and one line here.
FORMATS: dict[str, tuple[str, str]] = {
    "nuscenes": ("tritool.data.sources.nuscenes", "NuScenesSource"),
    "mcap": ("tritool.data.sources.mcap", "McapSource"),
    "waymo-v1": ("tritool.data.sources.waymo", "WaymoV1Source"),
    "waymo-v2": ("tritool.data.sources.waymo", "WaymoV2Source"),
}


def _registry() -> dict[str, type[Source]]:
    import importlib

    return {name: getattr(importlib.import_module(mod), cls) for name, (mod, cls) in FORMATS.items()}


def format_names() -> list[str]:
    return list(_registry())


def open_source(path: str | Path, fmt: str = "auto", **options) -> Source:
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
    return reg[fmt](path, **options)


__all__ = ["BadRecord", "Source", "Unit", "format_names", "open_source"]
