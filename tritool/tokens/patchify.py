"""Patchify triplanes into tokens (ViT-style) and the reference tokenizer (patchify + one linear layer).

Token order (stored with every export as the layout table): planes xy, xz, yz; within a plane, patch rows
(along the plane's first axis) then patch columns, i.e. row-major over the patch grid. Token features:
for a patch of P_ij (D, Si, Sj) covering cells [r*pi:(r+1)*pi, c*pj:(c+1)*pj], feature index
f = (a * pj + b) * D + d for in-patch offsets a (rows), b (columns) and channel d.
With halfplane, P_xy and P_xz keep only patch rows with x >= 0 (rows Sx/(2 px) .. Sx/px - 1); the layout
keeps their absolute row numbers so positions stay comparable with full-plane tokens.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from tritool.model.triplane import PLANES, Triplane, plane_axes
from tritool.tokens.budget import plane_patch_grid


@dataclass(frozen=True)
class TokenLayout:
    grid: tuple[int, int, int]
    patch: tuple[int, int, int]
    halfplane: bool
    channels: int

    def plane(self, name: str) -> tuple[int, int, int, int, int]:
        """(row0, rows, cols, pi, pj) for one plane."""
        row0, rows, cols = plane_patch_grid(self.grid, self.patch, name, self.halfplane)
        a, b = plane_axes(name)
        return row0, rows, cols, self.patch[a], self.patch[b]

    def feature_dim(self, name: str) -> int:
        _, _, _, pi, pj = self.plane(name)
        return self.channels * pi * pj

    def counts(self) -> dict[str, int]:
        return {p: self.plane(p)[1] * self.plane(p)[2] for p in PLANES}

    def table(self) -> list[tuple[str, int, int]]:
        """(plane, patch row, patch column) of every token, in order."""
        out = []
        for name in PLANES:
            row0, rows, cols, _, _ = self.plane(name)
            out += [(name, row0 + r, c) for r in range(rows) for c in range(cols)]
        return out

    def to_dict(self) -> dict:
        return {"grid": list(self.grid), "patch": list(self.patch), "halfplane": self.halfplane,
                "channels": self.channels, "planes": list(PLANES), "counts": self.counts(),
                "feature_dims": {p: self.feature_dim(p) for p in PLANES},
                "feature_order": "f = (a * p_j + b) * D + d (a: in-patch row, b: in-patch column, d: channel)",
                "token_order": "planes xy, xz, yz; patch rows then patch columns (row-major)",
                "tokens": [list(t) for t in self.table()]}


def patchify_plane(plane: torch.Tensor, pi: int, pj: int, row0: int = 0, rows: int | None = None) -> torch.Tensor:
    """plane (B, D, Si, Sj) -> tokens (B, rows*cols, pi*pj*D), patch rows row0..row0+rows-1."""
    B, D, Si, Sj = plane.shape
    R, C = Si // pi, Sj // pj
    x = plane.reshape(B, D, R, pi, C, pj).permute(0, 2, 4, 3, 5, 1)  # (B, R, C, pi, pj, D)
    rows = R - row0 if rows is None else rows
    x = x[:, row0:row0 + rows]
    return x.reshape(B, rows * C, pi * pj * D)


def unpatchify_plane(tokens: torch.Tensor, D: int, pi: int, pj: int, rows: int, cols: int) -> torch.Tensor:
    """Inverse of patchify_plane for a full plane: (B, rows*cols, pi*pj*D) -> (B, D, rows*pi, cols*pj)."""
    B = tokens.shape[0]
    x = tokens.reshape(B, rows, cols, pi, pj, D).permute(0, 5, 1, 3, 2, 4)
    return x.reshape(B, D, rows * pi, cols * pj)


def patchify_triplane(planes: Triplane, layout: TokenLayout) -> dict[str, torch.Tensor]:
    """Triplane -> {plane: (B, L_plane, F_plane)} in layout order."""
    out = {}
    for name, plane in zip(PLANES, planes):
        row0, rows, _, pi, pj = layout.plane(name)
        out[name] = patchify_plane(plane, pi, pj, row0, rows)
    return out


def token_positions(layout: TokenLayout) -> torch.Tensor:
    """(L, 3) integer positions per token: plane id (0 xy, 1 xz, 2 yz), patch row, patch column."""
    return torch.tensor([(PLANES.index(p), r, c) for p, r, c in layout.table()], dtype=torch.long)


class TriplaneTokenizer(nn.Module):
    """Reference tokenizer (SPEC §5): patchify each plane, one linear layer per plane to D_AR, concatenate.

    Trains jointly with a policy model; patch sizes can change without retraining the triplane model.
    """

    def __init__(self, layout: TokenLayout, d_ar: int = 2048):
        super().__init__()
        self.layout = layout
        self.proj = nn.ModuleDict({p: nn.Linear(layout.feature_dim(p), d_ar) for p in PLANES})
        self.register_buffer("positions", token_positions(layout), persistent=False)

    def forward(self, planes: Triplane | dict[str, torch.Tensor]) -> torch.Tensor:
        """Triplane, or already patchified {plane: (B, L_p, F_p)} -> (B, L, D_AR)."""
        patches = patchify_triplane(planes, self.layout) if isinstance(planes, Triplane) else planes
        return torch.cat([self.proj[p](patches[p]) for p in PLANES], dim=1)
