"""Triplane storage and sampling (SPEC §2, paper §3.3).

Planes are stored channels-first for grid_sample: P_xy (B, D, Sx, Sy), P_xz (B, D, Sx, Sz),
P_yz (B, D, Sy, Sz); i.e. the first spatial axis of P_ij is axis i. grid_sample reads grid[..., 0]
as the *width* (last) axis and grid[..., 1] as the height axis, so sampling P_xy at (x, y) passes
(n_y, n_x). The one-hot tests in tests/model/test_triplane.py pin this down.

Sampling runs at the points' precision (at least float32): bf16 planes (FSQ under autocast) are upcast,
the sample positions never rounded to bf16 (0.19 cells of a 96-cell axis near its edge).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from tritool.model.precision import full_precision

# The plane axes, defined here once (lifting, the renderer's gather sampler and the token layout import them).
# Grid axes are 0 = x, 1 = y, 2 = z. Plane p, in Triplane order, spans PLANE_AXES[p] = (row axis, column
# axis) and collapses PLANE_NORMALS[p], its orthogonal axis.
PLANES = ("xy", "xz", "yz")
PLANE_AXES = ((0, 1), (0, 2), (1, 2))
PLANE_NORMALS = (2, 1, 0)


def plane_axes(plane: str) -> tuple[int, int]:
    """(row axis, column axis) of a plane by name ("xy", "xz", "yz"); axes 0 = x, 1 = y, 2 = z."""
    return PLANE_AXES[PLANES.index(plane)]


class Triplane(NamedTuple):
    xy: torch.Tensor  # (B, D, Sx, Sy)
    xz: torch.Tensor  # (B, D, Sx, Sz)
    yz: torch.Tensor  # (B, D, Sy, Sz)

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        return (self.xy.shape[2], self.xy.shape[3], self.xz.shape[3])

    @property
    def channels(self) -> int:
        return self.xy.shape[1]


def _sample_plane(plane: torch.Tensor, n_rows: torch.Tensor, n_cols: torch.Tensor) -> torch.Tensor:
    """plane (B, D, R, C); normalised coords (B, M) along rows and columns -> (B, M, D)."""
    grid = full_precision(torch.stack([n_cols, n_rows], dim=-1)[:, :, None, :])  # (B, M, 1, 2): x=width=columns
    dtype = torch.promote_types(plane.dtype, grid.dtype)
    out = F.grid_sample(plane.to(dtype), grid.to(dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[..., 0].transpose(1, 2)


def sample_triplane(planes: Triplane, n_xyz: torch.Tensor) -> torch.Tensor:
    """Features at normalised grid points n_xyz (B, M, 3) in [-1, 1]: elementwise product of the three
    bilinear samples -> (B, M, D). Points outside the box read zeros (callers mask them)."""
    n = n_xyz.unbind(-1)
    f_xy, f_xz, f_yz = (_sample_plane(plane, n[r], n[c]) for plane, (r, c) in zip(planes, PLANE_AXES))
    return f_xy * f_xz * f_yz


def inside_box(n_xyz: torch.Tensor) -> torch.Tensor:
    """(..., 3) normalised coords -> (...) bool, True inside the triplane box."""
    return (n_xyz.abs() <= 1.0).all(dim=-1)
