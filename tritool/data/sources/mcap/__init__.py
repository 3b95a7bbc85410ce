"""MCAP logs (ROS 2 / protobuf / foxglove schemas): one unit per file. The adapter is `source.McapSource`;
the other modules are its pieces (module list in source.py's docstring); `write.py` writes Frames as a log."""

from tritool.data.sources.mcap.options import McapOptions
from tritool.data.sources.mcap.source import McapSource

__all__ = ["McapOptions", "McapSource"]
