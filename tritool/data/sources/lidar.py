"""LiDAR depth labels, shared by the sources that have a LiDAR (DGP, nuScenes LIDAR_TOP): a sweep's points
projected into one camera (geometry/depth.py: nearest point per pixel) as the shard format's depth PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS, encode_depth_png
from tritool.data.sources.base import BadRecord
from tritool.data.sources.files import read_record_file
from tritool.geometry.depth import points_depth_image

LIDAR_DEPTH_SCALE = 1.0 / 256.0  # metres per depth PNG unit: 3.9 mm steps, 256 m range (KITTI's choice)
MAX_POINT_CLOUD_BYTES = 256 * 2**20  # a point cloud file (or npz member, uncompressed) larger is refused


def lidar_depth_png(points_lidar: np.ndarray, T_lidar_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                    where: str) -> tuple[bytes, int, int] | BadRecord:
    """(depth PNG bytes at LIDAR_DEPTH_SCALE, pixels with depth, pixels left out beyond its range) of points
    (N, 3) in the LiDAR frame seen by a camera T_lidar_cam (camera -> LiDAR frame, 4x4) with K for a
    (height, width) image. The size comes from source metadata and the raster is allocated here, before any
    image check: over DEFAULT_MAX_IMAGE_PIXELS is a BadRecord."""
    if width * height > DEFAULT_MAX_IMAGE_PIXELS:
        return BadRecord(where, f"image size {width}x{height} is over {DEFAULT_MAX_IMAGE_PIXELS} pixels")
    depth = points_depth_image(points_lidar, T_lidar_cam, K, width, height)
    landed = depth[depth > 0]
    beyond = int(np.count_nonzero(np.round(landed.astype(np.float64) / LIDAR_DEPTH_SCALE) > 65535))
    return encode_depth_png(depth, LIDAR_DEPTH_SCALE, far="drop", sparse=True), landed.size - beyond, beyond


def read_lidar_bin(path: Path, columns: int = 5) -> np.ndarray | BadRecord:
    """A raw little-endian float32 point file (nuScenes `.pcd.bin`: x, y, z, intensity, ring per point, in
    the sensor frame) -> XYZ (N, 3) float64, rows with NaN/inf dropped; bounded by MAX_POINT_CLOUD_BYTES."""
    data = read_record_file(path, "point cloud", MAX_POINT_CLOUD_BYTES)
    if isinstance(data, BadRecord):
        return data
    if len(data) % (4 * columns):
        return BadRecord(str(path), f"{len(data)} bytes is not a whole number of points ({columns} float32 each)")
    xyz = np.frombuffer(data, dtype="<f4").reshape(-1, columns)[:, :3].astype(np.float64)
    return xyz[np.isfinite(xyz).all(axis=1)]
