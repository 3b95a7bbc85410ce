"""nuScenes v1.0 tables + images: `source.NuScenesSource` (layout and conventions in its docstring)."""

from tritool.data.sources.nuscenes.source import NuScenesSource

__all__ = ["NuScenesSource"]
