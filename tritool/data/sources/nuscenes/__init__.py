"""nuScenes v1.0 tables + images: `source.NuScenesSource` (layout and conventions in its docstring)."""

from tritool.data.sources.nuscenes.source import NuScenesOptions, NuScenesSource

__all__ = ["NuScenesOptions", "NuScenesSource"]
