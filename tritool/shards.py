"""Public reader API for tritool frame shards: `ShardSet(dir).iter_frames(split="val")`."""

from tritool.data.frame import CameraImage, Frame
from tritool.data.schema import row_to_frame
from tritool.data.frame_shards import RowRef, ShardSet, manifest_hash

__all__ = ["CameraImage", "Frame", "RowRef", "ShardSet", "manifest_hash", "row_to_frame"]
