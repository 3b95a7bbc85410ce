"""Source adapters: one small module per layout, one interface (`Source` in base.py).

`SOURCES` maps a --format name to its adapter class; `open_source` picks one (or detects it).
"""

from __future__ import annotations

from pathlib import Path

from tritool.data.sources.base import BadRecord, Source, Unit
from tritool.errors import TritoolError


def _registry() -> dict[str, type[Source]]:
    from tritool.data.sources import nuscenes

    reg: dict[str, type[Source]] = {"nuscenes": nuscenes.NuScenesSource}
    for modname, clsname, key in [
        ("mcap_source", "McapSource", "mcap"),
        ("waymo_v1", "WaymoV1Source", "waymo-v1"),
        ("waymo_v2", "WaymoV2Source", "waymo-v2"),
    ]:
        try:
            mod = __import__(f"tritool.data.sources.{modname}", fromlist=[clsname])
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("tritool.data.sources"):
                continue  # adapter not written yet
            raise
        reg[key] = getattr(mod, clsname)
    return reg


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
