"""Where to evaluate the triplane along each ray (SPEC §4).

Samples are spaced uniformly in **grid (contracted) space**: the ray's image under `ego_to_grid` is a
polyline (each axis map is piecewise linear in metres, so between the t where the ray crosses an axis knot
every grid coordinate is affine in t). We cut the ray at those crossings, measure the polyline's length in
cells, and place samples at equal grid-space arc length, mapping each back to its t exactly. An outer cell
(12 m) then gets as many samples as an inner one (1 m): far space is sampled sparsely in metres.

All t are camera depths in metres (dirs have unit camera z). Samples are bins: `edges` (..., S+1) bound
S intervals, `t` (..., S) is one point inside each (its centre in grid space, or jittered when
stratified), and the compositing deltas are the edge differences, so Σ deltas = t_far - t_near exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from tritool.geometry.grid import GridSpec, ego_to_grid


class RaySamples(NamedTuple):
    t: torch.Tensor  # (B, R, S) sample depths (m)
    edges: torch.Tensor  # (B, R, S+1) bin edges (m); edges[..., 0] = t_near, edges[..., -1] = t_far
    t_near: torch.Tensor  # (B, R) where the ray enters the box (>= near)
    t_far: torch.Tensor  # (B, R) where it leaves the box; == t_near for rays that miss it
    hit: torch.Tensor  # (B, R) bool: the ray crosses the box beyond `near`


def ray_box_intersection(origins: torch.Tensor, dirs: torch.Tensor, grid: GridSpec, near: float
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab test against the triplane box (ego metres, `grid.extent_m`).

    origins, dirs (..., 3) -> t_near (...), t_far (...), hit (...) bool, with t_near = max(entry, near);
    rays that miss get t_near = t_far = near.
    """
    lo = torch.tensor([e[0] for e in grid.extent_m], dtype=origins.dtype, device=origins.device)
    hi = torch.tensor([e[1] for e in grid.extent_m], dtype=origins.dtype, device=origins.device)
    # A zero direction component never crosses that slab: inside it the slab is (-inf, inf), outside empty.
    parallel = dirs.abs() < 1e-12
    safe = torch.where(parallel, torch.ones_like(dirs), dirs)
    t0 = (lo - origins) / safe
    t1 = (hi - origins) / safe
    inside = (origins >= lo) & (origins <= hi)
    inf = torch.full_like(t0, float("inf"))
    t_lo = torch.where(parallel, torch.where(inside, -inf, inf), torch.minimum(t0, t1))
    t_hi = torch.where(parallel, torch.where(inside, inf, -inf), torch.maximum(t0, t1))
    enter = t_lo.amax(dim=-1).clamp(min=near)
    exit_ = t_hi.amin(dim=-1)
    hit = exit_ > enter
    t_near = torch.where(hit, enter, torch.full_like(enter, near))
    t_far = torch.where(hit, exit_, t_near)
    return t_near, t_far, hit


def grid_arclength(origins: torch.Tensor, dirs: torch.Tensor, grid: GridSpec, t_near: torch.Tensor,
                   t_far: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cumulative grid-space arc length along each ray at its breakpoints.

    Breakpoints: t_near, t_far and every knot crossing of every axis, clamped into [t_near, t_far] and
    sorted; between two of them the grid-space path is a straight segment, so chord length = arc length.
    Returns t_k (..., K) and s_k (..., K) (cells, s_k[..., 0] = 0), K = 2 + total knot count.
    """
    crossings = [t_near[..., None], t_far[..., None]]
    for i, axis in enumerate((grid.x, grid.y, grid.z)):
        knots = torch.tensor(axis.m_knots, dtype=origins.dtype, device=origins.device)
        d = dirs[..., i : i + 1]
        ok = d.abs() > 1e-12
        t = (knots - origins[..., i : i + 1]) / torch.where(ok, d, torch.ones_like(d))
        crossings.append(torch.where(ok, t, t_near[..., None]))  # parallel axis: no crossing, harmless duplicate
    t_k = torch.cat(crossings, dim=-1)
    t_k = torch.minimum(torch.maximum(t_k, t_near[..., None]), t_far[..., None]).sort(dim=-1).values
    g_k = ego_to_grid(origins[..., None, :] + t_k[..., None] * dirs[..., None, :], grid)
    seg = (g_k[..., 1:, :] - g_k[..., :-1, :]).norm(dim=-1)
    s_k = torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(dim=-1)], dim=-1)
    return t_k, s_k


def interp_monotone(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """Batched piecewise-linear interpolation f(x) through (xp, fp); xp (..., K) non-decreasing, x (..., N).

    Zero-length intervals of xp (repeated breakpoints) are skipped; x outside [xp_0, xp_-1] clamps.
    """
    K = xp.shape[-1]
    idx = torch.searchsorted(xp.contiguous(), x.contiguous(), right=True).clamp(1, K - 1)
    x0, x1 = xp.gather(-1, idx - 1), xp.gather(-1, idx)
    f0, f1 = fp.gather(-1, idx - 1), fp.gather(-1, idx)
    span = x1 - x0
    w = torch.where(span > 0, (x - x0) / torch.where(span > 0, span, torch.ones_like(span)), torch.zeros_like(x))
    return f0 + w.clamp(0, 1) * (f1 - f0)


def sample_uniform_grid(origins: torch.Tensor, dirs: torch.Tensor, grid: GridSpec, n_samples: int,
                        near: float, stratified: bool = False, generator: torch.Generator | None = None
                        ) -> RaySamples:
    """n_samples bins per ray, equal in grid-space arc length between box entry and exit.

    origins, dirs (B, R, 3). Each sample sits at its bin's grid-space centre, or uniformly jittered inside
    the bin (in grid space) when `stratified` (training).
    """
    t_near, t_far, hit = ray_box_intersection(origins, dirs, grid, near)
    t_k, s_k = grid_arclength(origins, dirs, grid, t_near, t_far)
    s_total = s_k[..., -1:]
    steps = torch.arange(n_samples + 1, dtype=origins.dtype, device=origins.device) / n_samples
    s_edges = steps * s_total  # (B, R, S+1)
    if stratified:
        u = torch.rand(s_edges.shape[:-1] + (n_samples,), generator=generator, dtype=origins.dtype,
                       device=origins.device)
    else:
        u = torch.full(s_edges.shape[:-1] + (n_samples,), 0.5, dtype=origins.dtype, device=origins.device)
    s_mid = s_edges[..., :-1] + u * (s_edges[..., 1:] - s_edges[..., :-1])
    edges = interp_monotone(s_edges, s_k, t_k)
    t = interp_monotone(s_mid, s_k, t_k)
    # pin the ends exactly (interpolation rounding must not move the box faces)
    edges = torch.cat([t_near[..., None], edges[..., 1:-1], t_far[..., None]], dim=-1)
    return RaySamples(t=t, edges=edges, t_near=t_near, t_far=t_far, hit=hit)


def sample_importance(edges: torch.Tensor, weights: torch.Tensor, n: int, stratified: bool = False,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """Inverse-CDF samples from the piecewise-constant pdf the coarse weights define over their bins.

    edges (..., S+1), weights (..., S) (treated as constants) -> t (..., n), sorted. Deterministic draws
    are the centres of n equal CDF strata; stratified draws jitter inside each stratum.
    """
    w = weights.detach() + 1e-5  # keep every bin reachable, and rays with no weight uniform
    pdf = w / w.sum(dim=-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[..., :1]), pdf.cumsum(dim=-1)], dim=-1).clamp(max=1.0)
    shape = cdf.shape[:-1] + (n,)
    jitter = torch.rand(shape, generator=generator, dtype=cdf.dtype, device=cdf.device) if stratified else 0.5
    u = ((torch.arange(n, dtype=cdf.dtype, device=cdf.device) + jitter) / n).expand(shape)
    return interp_monotone(u, cdf, edges.detach())


def merge_samples(t_a: torch.Tensor, t_b: torch.Tensor, t_near: torch.Tensor, t_far: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Union of two sample sets along the same rays, sorted, with new bins (edges at midpoints).

    t_a (..., Sa), t_b (..., Sb) -> t (..., Sa+Sb), edges (..., Sa+Sb+1), order (..., Sa+Sb) indices into
    cat([t_a, t_b]) (so per-sample values computed for each set can be gathered into the merged order).
    """
    t, order = torch.cat([t_a, t_b], dim=-1).sort(dim=-1)
    mid = 0.5 * (t[..., 1:] + t[..., :-1])
    edges = torch.cat([t_near[..., None], mid, t_far[..., None]], dim=-1)
    return t, edges, order
