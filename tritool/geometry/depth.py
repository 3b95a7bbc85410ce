"""Point clouds -> sparse depth images (LiDAR depth labels for DGP and nuScenes).

Pure numpy; the projection is camera.project's (OpenCV axes, K with skew, pixel centres at integers).
"""

from __future__ import annotations

import numpy as np

from tritool.geometry.camera import project


def points_depth_image(points_a: np.ndarray, T_a_cam: np.ndarray, K: np.ndarray, width: int, height: int
                       ) -> np.ndarray:
    """Camera-z depth (H, W) float32 of points (N, 3) given in frame a, seen by the camera T_a_cam (4, 4)
    (camera -> frame a) with intrinsics K (3, 3) for a (height, width) image; 0 where no point lands.

    A point lands on the pixel whose centre is nearest its projection: pixel (i, j) covers
    u in [i - 0.5, i + 0.5), v in [j - 0.5, j + 0.5). Points behind the camera (z <= 1e-6) or landing outside
    the image are dropped; where several land on one pixel the NEAREST (smallest z) is kept, whatever their
    order (DGP's own generate_depth_map keeps the last one written). Projected in float64."""
    p = np.asarray(points_a, dtype=np.float64).reshape(-1, 3)
    uv, z, in_front = project(np.asarray(K, dtype=np.float64), np.asarray(T_a_cam, dtype=np.float64), p)
    col = np.floor(uv[:, 0] + 0.5)
    row = np.floor(uv[:, 1] + 0.5)
    keep = in_front & (col >= 0) & (col < width) & (row >= 0) & (row < height)  # NaN compares False: dropped
    flat = row[keep].astype(np.int64) * int(width) + col[keep].astype(np.int64)
    zk = z[keep]
    order = np.lexsort((zk, flat))  # by pixel, nearest first within a pixel
    flat, zk = flat[order], zk[order]
    first = np.ones(flat.size, dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    depth = np.zeros(int(height) * int(width), dtype=np.float32)  # only the landed pixels are touched
    depth[flat[first]] = zk[first]
    return depth.reshape(int(height), int(width))
