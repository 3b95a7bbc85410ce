"""Waymo Open Dataset: v1 TFRecords of Frame protos (`v1.WaymoV1Source`, records read by `tfrecord`) and
the v2 Parquet component layout (`v2.WaymoV2Source`)."""

from tritool.data.sources.waymo.v1 import WaymoV1Options, WaymoV1Source
from tritool.data.sources.waymo.v2 import WaymoV2Options, WaymoV2Source

__all__ = ["WaymoV1Options", "WaymoV1Source", "WaymoV2Options", "WaymoV2Source"]
