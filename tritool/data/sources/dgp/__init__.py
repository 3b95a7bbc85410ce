"""TRI's DGP SceneDataset (DDAD): `source.DgpSource` (layout and conventions in its docstring), JSON records
in `records`."""

from tritool.data.sources.dgp.source import DgpOptions, DgpSource

__all__ = ["DgpOptions", "DgpSource"]
