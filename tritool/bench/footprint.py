"""Where a camera's content lies relative to the triplane grid, and what one pixel gets there (the capacity
ladder's footprint analysis: a question about the grid, answered with the renderer's sampler, not part of it).

For every pixel with a surface depth (a depth label, or a rendered depth where a set has none):
- region: `inner` (inside the box, every axis in its finest segment: the paper's inner cells), `outer`
  (inside the box, some axis in a coarser outer segment), `beyond` (outside the box, or no surface: sky);
- footprint_m: the pixel's side at that camera depth, depth / sqrt(fx fy) (on a plane perpendicular to the
  optical axis; an oblique surface such as the road stretches it further along the ray);
- cell_m: the cell's side there, the geometric mean of the three axes' metres per cell at the point;
  pixels_per_cell = cell_m / footprint_m: above 1, one cell spans several pixels and the plane cannot hold
  the detail between them whatever the decoder does;
- samples_per_cell: the renderer's coarse samples per grid cell along the ray, n_samples over the cells the
  ray crosses inside the box (uniform in grid space, so the same all along one ray), and sample_spacing_m:
  metres of camera depth between two samples at the surface.
Pure functions on one camera: depth (H, W) metres of camera z (0, inf or nan = no surface), K (3, 3) for
H x W, T_ego_cam (4, 4).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from tritool.geometry.camera import pixel_grid, pixel_rays
from tritool.geometry.grid import AxisSpec, GridSpec, ego_to_grid
from tritool.model.render.sampler import grid_arclength, ray_box_intersection

REGIONS = ("inner", "outer", "beyond")
DEPTH_BIN_EDGES_M = (0.0, 2.0, 5.0, 10.0, 20.0, 40.0, 80.0, 160.0, 320.0, math.inf)


def axis_metres_per_cell(m: np.ndarray, axis: AxisSpec) -> np.ndarray:
    """Metres per cell of `axis` at ego coordinates m (...): the slope of the knot segment holding m (the end
    segments' beyond the box)."""
    g, mk = np.asarray(axis.g_knots, np.float64), np.asarray(axis.m_knots, np.float64)
    slopes = np.diff(mk) / np.diff(g)
    seg = np.clip(np.searchsorted(mk, m, side="right") - 1, 0, len(slopes) - 1)
    return slopes[seg]


def finest_segment(axis: AxisSpec) -> tuple[float, float]:
    """(lo, hi) metres of the axis's finest knot segment (the inner cells)."""
    slopes = np.diff(axis.m_knots) / np.diff(axis.g_knots)
    i = int(np.argmin(slopes))
    return axis.m_knots[i], axis.m_knots[i + 1]


def pixel_footprints(depth: np.ndarray, K: np.ndarray, T_ego_cam: np.ndarray, grid: GridSpec,
                     n_samples: int, near: float = 0.3) -> dict[str, np.ndarray]:
    """Per pixel (H, W): region (int index into REGIONS), depth_m, footprint_m, cell_m, pixels_per_cell,
    samples_per_cell, sample_spacing_m (nan where the pixel has no surface inside the box)."""
    depth = np.asarray(depth, np.float64)
    H, W = depth.shape
    K = np.asarray(K, np.float64)
    T = np.asarray(T_ego_cam, np.float64)
    uv = pixel_grid(H, W)
    origins, dirs = pixel_rays(K, T, uv)  # (H, W, 3), dirs with unit camera z: t = camera depth
    has = np.isfinite(depth) & (depth > 0)
    d = np.where(has, depth, 0.0)
    points = origins + d[..., None] * dirs
    axes = (grid.x, grid.y, grid.z)
    lo = np.array([e[0] for e in grid.extent_m])
    hi = np.array([e[1] for e in grid.extent_m])
    in_box = has & np.all((points >= lo) & (points <= hi), axis=-1)
    fine = np.array([finest_segment(a) for a in axes])  # (3, 2)
    in_fine = np.all((points >= fine[:, 0]) & (points <= fine[:, 1]), axis=-1)
    region = np.where(in_box, np.where(in_fine, 0, 1), 2)

    footprint = d / math.sqrt(K[0, 0] * K[1, 1])
    per_axis = np.stack([axis_metres_per_cell(points[..., i], a) for i, a in enumerate(axes)], -1)
    cell = np.exp(np.log(per_axis).mean(-1))

    o = torch.from_numpy(origins.reshape(1, -1, 3))
    r = torch.from_numpy(dirs.reshape(1, -1, 3))
    t_near, t_far, hit = ray_box_intersection(o, r, grid, near)
    _, s_k = grid_arclength(o, r, grid, t_near, t_far)
    cells_crossed = s_k[..., -1].numpy().reshape(H, W)
    samples_per_cell = np.where(hit.numpy().reshape(H, W) & (cells_crossed > 0),
                                n_samples / np.maximum(cells_crossed, 1e-12), np.nan)
    # cells per metre of t at the surface: |d / metres-per-cell| per axis (each axis map is linear there)
    cells_per_t = np.linalg.norm(dirs / per_axis, axis=-1)
    spacing = 1.0 / (samples_per_cell * cells_per_t)

    nan = np.full_like(d, np.nan)
    ok = in_box
    return {"region": region, "depth_m": np.where(has, depth, nan),
            "footprint_m": np.where(ok, footprint, nan), "cell_m": np.where(ok, cell, nan),
            "pixels_per_cell": np.where(ok, cell / np.maximum(footprint, 1e-12), nan),
            "samples_per_cell": np.where(ok, samples_per_cell, nan), "sample_spacing_m": np.where(ok, spacing, nan)}


def footprint_statistics(depth: np.ndarray, K: np.ndarray, T_ego_cam: np.ndarray, grid: GridSpec,
                         n_samples: int, near: float = 0.3, bin_edges=DEPTH_BIN_EDGES_M,
                         labelled_only: bool = False) -> dict:
    """One camera's summary: the share of pixels per region, and per depth bin [lo, hi) metres the share of
    pixels there and the median footprint_m, cell_m, pixels_per_cell, samples_per_cell, sample_spacing_m of
    its in-box pixels (None where the bin has none).

    labelled_only: depth is a sparse label (LiDAR points projected into the image), where 0 means "no point
    here", not "sky": shares are then of the labelled pixels, and `labelled` says how many those are. A dense
    map (rendered depth, the synthetic sample's) counts a pixel without a surface as beyond the grid."""
    px = pixel_footprints(depth, K, T_ego_cam, grid, n_samples, near)
    has = np.isfinite(px["depth_m"])
    labelled = float(has.sum()) / has.size
    if labelled_only:
        px = {k: v[has] for k, v in px.items()}
    n = max(int(px["region"].size), 1)
    shares = {name: float((px["region"] == k).sum()) / n for k, name in enumerate(REGIONS)}
    bins = []
    d = px["depth_m"]
    for lo, hi in zip(bin_edges[:-1], bin_edges[1:]):
        sel = np.isfinite(d) & (d >= lo) & (d < hi)
        entry = {"lo_m": lo, "hi_m": None if math.isinf(hi) else hi, "share": float(sel.sum()) / n,
                 **{f"share_{name}": float((sel & (px["region"] == k)).sum()) / n for k, name in enumerate(REGIONS)}}
        box = sel & (px["region"] < 2)
        for key in ("footprint_m", "cell_m", "pixels_per_cell", "samples_per_cell", "sample_spacing_m"):
            entry[key] = float(np.median(px[key][box])) if box.any() else None
        bins.append(entry)
    return {"pixels": int(px["region"].size), "labelled": labelled, "labelled_only": labelled_only,
            "no_surface": float((~np.isfinite(d)).sum()) / n, "shares": shares, "bins": bins}
