"""Triplane features at points for the renderer: `sample_triplane` or a faster, numerically identical path.

Why a second path: on CPU, grid_sample's backward scatters into the (channels-first) plane one channel at a
time and parallelises over the batch only, so with B = 1 the paper-size render backward spends ~20 s in
it (benchmarks/render.py). Bilinear sampling with zero padding is a 4-tap weighted sum of plane rows, which
`F.embedding_bag(mode="sum", per_sample_weights=...)` does on a channels-last (cells, D) table, with a
vectorised, multi-threaded backward into that table (5-10x faster here).

`sample_triplane_gather` reproduces grid_sample(bilinear, zeros, align_corners=False) exactly, including
the width/height axis convention of tritool.model.triplane (tests/model/test_render.py compares values and
plane gradients with `sample_triplane`). It gives no gradient with respect to the point coordinates
(the renderer's sample points are constants); `triplane_features` falls back to `sample_triplane` when
they require one.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from tritool.model.triplane import Triplane, sample_triplane

PLANE_SAMPLERS = ("gather", "grid_sample")


def plane_table(plane: torch.Tensor) -> torch.Tensor:
    """(B, D, R, C) channels-first plane -> (B*R*C, D) rows, row index b*R*C + r*C + c."""
    B, D, R, C = plane.shape
    return plane.permute(0, 2, 3, 1).reshape(B * R * C, D)


def bilinear_taps(n_rows: torch.Tensor, n_cols: torch.Tensor, rows: int, cols: int
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """grid_sample(align_corners=False, padding zeros) as 4 taps per point.

    n_rows, n_cols (B, M) normalised coords -> indices (B, M, 4) into the plane's (b, r, c) rows (batch offset
    included) and weights (B, M, 4); taps outside the plane get weight 0 (and a valid dummy index).
    """
    B, M = n_rows.shape
    # align_corners=False: n = -1 is the left edge of pixel 0, so pixel centre c sits at (2c + 1) / C - 1.
    y = ((n_rows + 1.0) * rows - 1.0) * 0.5
    x = ((n_cols + 1.0) * cols - 1.0) * 0.5
    y0f, x0f = torch.floor(y), torch.floor(x)
    wy1, wx1 = y - y0f, x - x0f
    wy0, wx0 = 1.0 - wy1, 1.0 - wx1
    y0, x0 = y0f.long(), x0f.long()
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1], dim=-1)
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1], dim=-1)
    w = torch.stack([wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1], dim=-1)
    valid = (ys >= 0) & (ys < rows) & (xs >= 0) & (xs < cols)
    base = (torch.arange(B, device=n_rows.device) * (rows * cols))[:, None, None]
    idx = torch.where(valid, base + ys.clamp(0, rows - 1) * cols + xs.clamp(0, cols - 1), base)
    return idx, w * valid


def _sample_table(table: torch.Tensor, rows: int, cols: int, n_rows: torch.Tensor, n_cols: torch.Tensor
                  ) -> torch.Tensor:
    """table (B*R*C, D) from `plane_table`; coords (B, M) -> (B, M, D)."""
    B, M = n_rows.shape
    idx, w = bilinear_taps(n_rows.detach(), n_cols.detach(), rows, cols)
    out = F.embedding_bag(idx.reshape(B * M, 4), table, per_sample_weights=w.reshape(B * M, 4).to(table.dtype),
                          mode="sum")
    return out.reshape(B, M, -1)


def sample_triplane_gather(planes: Triplane, n_xyz: torch.Tensor, tables: tuple[torch.Tensor, ...] | None = None
                           ) -> torch.Tensor:
    """Same as tritool.model.triplane.sample_triplane (B, M, 3) -> (B, M, D), via embedding_bag.

    `tables` = the three `plane_table`s when the caller reuses them across point chunks.
    """
    (sx, sy), sz = planes.xy.shape[2:], planes.xz.shape[3]
    t_xy, t_xz, t_yz = tables if tables is not None else tuple(plane_table(p) for p in planes)
    nx, ny, nz = n_xyz.unbind(-1)
    # P_xy rows are x, columns y; P_xz rows x, columns z; P_yz rows y, columns z (triplane.py layout).
    return (_sample_table(t_xy, sx, sy, nx, ny) * _sample_table(t_xz, sx, sz, nx, nz)
            * _sample_table(t_yz, sy, sz, ny, nz))


def triplane_features(planes: Triplane, n_xyz: torch.Tensor, method: str = "gather",
                      tables: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
    """Product-aggregated triplane features (B, M, D) at normalised points (B, M, 3) (zeros outside the box)."""
    if method == "grid_sample" or n_xyz.requires_grad:
        return sample_triplane(planes, n_xyz)
    if method != "gather":
        raise ValueError(f"unknown plane sampler {method!r}; one of {PLANE_SAMPLERS}")
    return sample_triplane_gather(planes, n_xyz, tables)
