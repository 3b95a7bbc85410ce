"""Triplane features at points for the renderer: `sample_triplane`, or a faster path with the same numbers.

Why a second path: on CPU, grid_sample's backward scatters into the channels-first plane one channel at a
time and parallelises over the batch only, so with B = 1 the paper-size step spends ~20 s there
(benchmarks/render.py). Bilinear sampling with zero padding is a 4-tap weighted sum of plane rows:
forward = `F.embedding_bag(mode="sum", per_sample_weights=...)` on a channels-last (cells, D) table,
backward = one sparse (cells x points) @ (points x D) product per plane. The autograd function saves only
the taps (144 bytes per point for the three planes) and recomputes the three samples in backward, instead of
keeping three (points, D) tensors for the product's gradient.

`sample_triplane_gather` reproduces grid_sample(bilinear, zeros, align_corners=False) and the axis
convention of tritool.model.triplane (P_xy rows x / columns y, P_xz rows x / columns z, P_yz rows y /
columns z); tests/model/test_render.py compares its values and plane gradients with `sample_triplane`.
It gives no gradient with respect to the point coordinates (the renderer's sample points are constants);
`triplane_features` falls back to `sample_triplane` when they require one.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from tritool.model.precision import full_precision
from tritool.model.triplane import PLANE_AXES, Triplane, sample_triplane

PLANE_SAMPLERS = ("gather", "grid_sample")


def plane_table(plane: torch.Tensor) -> torch.Tensor:
    """(B, D, R, C) channels-first plane -> contiguous (B*R*C, D) rows, row index b*R*C + r*C + c.

    At least float32 (bf16 planes under autocast are upcast in the same copy): the bilinear weights, i.e.
    where in the cell a sample sits, are applied in float32. The table is small (planes, not points)."""
    B, D, R, C = plane.shape
    dtype = full_precision(plane[:0]).dtype
    return plane.permute(0, 2, 3, 1).to(dtype, memory_format=torch.contiguous_format).reshape(B * R * C, D)


def bilinear_taps(n_xyz: torch.Tensor, sizes: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The 4 bilinear taps of each point on each plane, as grid_sample(align_corners=False, zeros) takes them.

    n_xyz (B, M, 3) normalised coords, sizes (Sx, Sy, Sz) -> idx (3, B*M, 4) int64 rows of each plane's
    `plane_table` (batch offset included), w (3, B*M, 4). Taps outside a plane get weight 0 (and a valid
    index), which is grid_sample's zero padding.
    """
    B, M, _ = n_xyz.shape
    n_xyz = full_precision(n_xyz)
    S = torch.tensor(sizes, dtype=n_xyz.dtype, device=n_xyz.device)
    # align_corners=False: n = -1 is the outer edge of cell 0, so cell centre i sits at n = (2i + 1) / S - 1.
    c = ((n_xyz.reshape(B * M, 3) + 1.0) * S - 1.0) * 0.5
    c0 = torch.floor(c)
    f1 = c - c0
    i0 = c0.long()
    i1 = i0 + 1
    S_long = S.long()
    w0 = (1.0 - f1) * ((i0 >= 0) & (i0 < S_long))
    w1 = f1 * ((i1 >= 0) & (i1 < S_long))
    i0 = torch.minimum(i0.clamp(min=0), S_long - 1)
    i1 = torch.minimum(i1.clamp(min=0), S_long - 1)
    batch = torch.arange(B, device=n_xyz.device).repeat_interleave(M)
    idx, w = [], []
    for r, col in PLANE_AXES:
        R, C = sizes[r], sizes[col]
        base = batch * (R * C)
        rows0, rows1 = base + i0[:, r] * C, base + i1[:, r] * C
        idx.append(torch.stack([rows0 + i0[:, col], rows0 + i1[:, col], rows1 + i0[:, col], rows1 + i1[:, col]], -1))
        w.append(torch.stack([w0[:, r] * w0[:, col], w0[:, r] * w1[:, col], w1[:, r] * w0[:, col],
                              w1[:, r] * w1[:, col]], -1))
    return torch.stack(idx), torch.stack(w)


def _gather(table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """sum_k w[p, k] table[idx[p, k]]: (P, D)."""
    return F.embedding_bag(idx, table, per_sample_weights=w.to(table.dtype), mode="sum")


def _scatter(idx: torch.Tensor, w: torch.Tensor, grad: torch.Tensor, rows: int) -> torch.Tensor:
    """Adjoint of `_gather`: grad_table[r] = sum over taps (p, k) with idx[p, k] = r of w[p, k] grad[p]."""
    P = idx.shape[0]
    points = torch.arange(P, device=idx.device).repeat_interleave(idx.shape[1])
    A = torch.sparse_coo_tensor(torch.stack([idx.reshape(-1), points]), w.reshape(-1).to(grad.dtype), (rows, P),
                                check_invariants=False)
    return torch.sparse.mm(A, grad)


class _TriplaneGatherProduct(torch.autograd.Function):
    """f = gather(xy) * gather(xz) * gather(yz); backward recomputes the three gathers from the saved taps."""

    @staticmethod
    def forward(ctx, t_xy, t_xz, t_yz, idx, w):
        ctx.save_for_backward(t_xy, t_xz, t_yz, idx, w)
        # in place on fresh gather outputs: each new (points, D) buffer costs page faults on CPU
        f = _gather(t_xy, idx[0], w[0])
        return f.mul_(_gather(t_xz, idx[1], w[1])).mul_(_gather(t_yz, idx[2], w[2]))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        t_xy, t_xz, t_yz, idx, w = ctx.saved_tensors
        tables = (t_xy, t_xz, t_yz)
        a, b, c = (_gather(tables[k], idx[k], w[k]) for k in range(3))
        # d/da = g b c, d/db = g a c, d/dc = g a b, with two new buffers (a and c are reused)
        g_c = grad * c
        g_a = g_c.mul(b)
        g_b = g_c.mul_(a)
        g_ab = a.mul_(b).mul_(grad)
        grads = (g_a, g_b, g_ab)
        out = [_scatter(idx[k], w[k], grads[k], tables[k].shape[0]) if ctx.needs_input_grad[k] else None
               for k in range(3)]
        return out[0], out[1], out[2], None, None


def sample_triplane_gather(planes: Triplane, n_xyz: torch.Tensor, tables: tuple[torch.Tensor, ...] | None = None
                           ) -> torch.Tensor:
    """Same as tritool.model.triplane.sample_triplane: n_xyz (B, M, 3) -> (B, M, D), zeros outside the box.

    `tables` = the three `plane_table`s, when the caller reuses them across point chunks.
    """
    B, M, _ = n_xyz.shape
    tables = tables if tables is not None else tuple(plane_table(p) for p in planes)
    idx, w = bilinear_taps(n_xyz.detach(), planes.shape_xyz)
    f = _TriplaneGatherProduct.apply(*tables, idx, w)
    return f.reshape(B, M, -1)


def triplane_features(planes: Triplane, n_xyz: torch.Tensor, method: str = "gather",
                      tables: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
    """Product-aggregated triplane features (B, M, D) at normalised points (B, M, 3) (zeros outside the box)."""
    if method == "grid_sample" or n_xyz.requires_grad:
        return sample_triplane(planes, n_xyz)
    if method != "gather":
        raise ValueError(f"unknown plane sampler {method!r}; one of {PLANE_SAMPLERS}")
    return sample_triplane_gather(planes, n_xyz, tables)
