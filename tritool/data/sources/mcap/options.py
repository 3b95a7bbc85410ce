"""The MCAP adapter's options (rules for each: source.py's docstring)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from tritool.data.sources.mcap.read import DEFAULT_MAX_CHUNK_MB
from tritool.data.sources.options import SourceOptions, option
from tritool.errors import TritoolError


@dataclass(frozen=True)
class McapOptions(SourceOptions):
    vehicle_frame: str | None = option(None, cli="--vehicle-frame",
                                       help="vehicle frame id (default: base_link, else the cameras' common ancestor)")
    world_frame: str | None = option(None, help="world frame id (default: first of map/world/odom/earth connected)")
    camera_map: dict[str, str] | None = option(None, cli="--camera-map",
                                               help="topic=NAME,... camera names (and only these topics)")
    calibration_topics: dict[str, str] | None = option(None, help="image topic=calibration topic,... pairing")
    static_tf_topics: tuple[str, ...] | None = option(None, help="topics whose transforms are static")
    camera_axes: str = option("opencv", help="camera frames are 'opencv' (optical) or 'flu' (x fwd, y left, z up)")
    sync_tolerance_ms: float = option(50.0, cli="--tolerance-ms", help="max spread of camera stamps in one frame")
    tf_tolerance_ms: float = option(50.0, help="max distance of a TF lookup from its sample")
    lookahead_s: float = option(1.0, help="how long an image may wait for the rest of its frame")
    tf_wait_s: float = option(2.0, help="how long a frame may wait for its transforms")
    max_pending_mb: float = option(256.0, help="most image data held while frames settle")
    scene: str | None = option(None, help="scene name of a single MCAP file (default: its stem)")
    cameras: tuple[str, ...] | None = option(None, cli="--cameras", help="camera names to keep (default all)")
    max_chunk_mb: float = option(float(DEFAULT_MAX_CHUNK_MB), cli="--max-chunk-mb",
                                 help="most decompressed chunk data held at once; larger chunks are refused")

    # Before typed options, the CLI's --tolerance-ms was its own option (an alias of sync_tolerance_ms);
    # part records of that time name it, unset (None) unless --tolerance-ms was given.
    RETIRED: ClassVar[dict] = {"tolerance_ms": None}

    def check(self) -> None:
        if self.camera_axes not in ("opencv", "flu"):
            raise TritoolError(f"{self.label('camera_axes')} must be 'opencv' or 'flu', got {self.camera_axes!r}")
        for name in ("sync_tolerance_ms", "tf_tolerance_ms", "lookahead_s", "tf_wait_s", "max_pending_mb",
                     "max_chunk_mb"):
            if getattr(self, name) < 0:
                raise TritoolError(f"{self.label(name)} must be >= 0, got {getattr(self, name)!r}")
