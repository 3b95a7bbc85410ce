"""Camera-aware lifting: multi-camera image features -> triplane (SPEC §3, paper §3.2).

Queries are triplane grid locations: their ego positions come from the scene parametrisation
(tritool.geometry.grid) and their content starts as a learned projection of a sinusoidal encoding of
the normalised grid location (plus, with `learned_queries`, a learned embedding per query, zero at the
start: a departure from SPEC §3, see the README). Each query attends to the image features through `sets` repetitions of

    per-image deformable attention  -> one value per (query, camera that sees it)
    cross-image attention           -> fuse those values over the cameras that see the query
    residual + LayerNorm, FFN + residual + LayerNorm

i.e. 2 sets = 4 attention layers, as in the paper. Per-image attention projects each query's 3D
reference points into every camera with its own K and T_ego_cam (tritool.geometry.camera.project),
samples the camera's value map (bilinear F.grid_sample, pure PyTorch) at learned offsets around each
visible projection and mixes the samples with learned weights, softmax-normalised over the *visible*
reference points only. Cross-image attention is a softmax over the cameras that see the query, with
logits q·k/sqrt(d) + log(visible fraction of reference points); its query projection starts at zero,
so at initialisation it is exactly the visibility-weighted mean over the cameras that see the point.

Nothing is tied to a camera index (no per-camera embedding) or to an image size: any N, any H x W,
and every batch item uses its own calibration (visibility is computed per (batch item, camera),
never from item 0). Queries never attend to each other, so all layers run on one chunk of
`query_chunk` queries at a time and the chunk is reduced into the planes before the next starts:
memory is bounded by the chunk, not by the 442k-query paper grid.

Variants:
- `grid`: Sx*Sy*Sz queries at cell centres (one reference point each); planes = mean of the updated
  queries along the orthogonal axis (P_xy averages z, P_xz averages y, P_yz averages x).
- `pillar`: Sx*Sy + Sx*Sz + Sy*Sz plane queries; each samples `pillar_points` reference points spread
  uniformly in grid space along its cell's orthogonal axis, and writes its own plane cell.

Pixel -> grid_sample coordinates: n = (u + 0.5) / W * 2 - 1 (align_corners=False, pixel centres at
integers), valid because every ImageEncoder's feature map spans the full image (exactly when H and W
are multiples of a CNN's stride, as in the presets; DinoV2Encoder resizes to a patch multiple itself).

Precision: projection, visibility, sampling positions and the plane sums are float32 under autocast too
(tritool.model.precision); value maps, offsets, attention logits and MLPs run in the autocast dtype.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from tritool.geometry.camera import in_image, project
from tritool.geometry.grid import GridSpec, cell_centers_ego, grid_to_ego, grid_to_normalized
from tritool.model.precision import float32_geometry, full_precision
from tritool.model.triplane import PLANE_AXES, PLANE_NORMALS, Triplane

VARIANTS = ("grid", "pillar")


# --------------------------------------------------------------------------------------------- pure functions


def sinusoidal_encoding(n_xyz: torch.Tensor, axis_mask: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """Sinusoidal encoding of normalised grid coordinates.

    n_xyz (Q, 3) in [-1, 1]; axis_mask (Q, 3) 1 for the axes the query has (a pillar query of P_xy has
    no z); -> (Q, 3 * 2 * n_freqs), frequencies pi * 2^k so the highest resolves single cells of a
    2^n_freqs-cell axis. Masked axes encode as zeros.
    """
    freqs = math.pi * (2.0 ** torch.arange(n_freqs, dtype=n_xyz.dtype, device=n_xyz.device))
    ang = n_xyz[..., None] * freqs  # (Q, 3, F)
    enc = torch.cat([ang.sin(), ang.cos()], dim=-1) * axis_mask[..., None]
    return enc.flatten(-2)


def project_reference_points(K: torch.Tensor, T_ego_cam: torch.Tensor, ref_ego: torch.Tensor,
                             image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Project reference points into every camera of every batch item.

    K (B, N, 3, 3), T_ego_cam (B, N, 4, 4), ref_ego (Q, Z, 3) ego metres, image_hw = (H, W) the pixel
    size K refers to. Returns n_uv (B, N, Q, Z, 2) grid_sample coordinates (x = column, y = row;
    align_corners=False) and visible (B, N, Q, Z) bool: in front of the camera and inside the image.
    Always at least float32, also under autocast (tritool.model.precision): bf16 would move pixels by ~2.
    """
    H, W = image_hw
    K, T_ego_cam, ref_ego = full_precision(K), full_precision(T_ego_cam), full_precision(ref_ego)
    with float32_geometry(ref_ego.device):
        uv, _, in_front = project(K[:, :, None, None], T_ego_cam[:, :, None, None], ref_ego[None, None])
        visible = in_front & in_image(uv, W, H)
        size = torch.tensor([W, H], dtype=uv.dtype, device=uv.device)
        n_uv = (uv + 0.5) / size * 2.0 - 1.0
    # Invisible projections get weight exactly 0 downstream; clamp keeps their (mirrored or huge)
    # coordinates finite and cheap for grid_sample.
    return n_uv.clamp(-2.0, 2.0), visible


def deformable_sample(value: torch.Tensor, loc: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted bilinear samples of one camera's multi-head value map.

    value (h, dh, Hf, Wf); loc (M, h, S, 2) grid_sample coordinates (x = column, y = row, [-1, 1],
    align_corners=False, zeros outside); weights (M, h, S). -> (M, h * dh):
    out[m, head*dh + c] = sum_s weights[m, head, s] * bilinear(value[head, c], loc[m, head, s]).

    Sampled at the positions' precision (at least float32): a bf16 value map (autocast) is upcast, never
    the positions rounded to bf16 (0.25 px steps at 128 columns). Returns that dtype.
    """
    h, dh = value.shape[:2]
    M = loc.shape[0]
    dtype = torch.promote_types(value.dtype, full_precision(loc).dtype)
    # Contiguous grid: the CPU kernel is ~6x slower on a strided one.
    grid = loc.permute(1, 0, 2, 3).to(dtype).contiguous()  # (h, M, S, 2)
    samples = F.grid_sample(value.to(dtype), grid, mode="bilinear", padding_mode="zeros",
                            align_corners=False)  # (h, dh, M, S)
    out = (samples * weights.permute(1, 0, 2)[:, None].to(dtype)).sum(-1)  # (h, dh, M)
    return out.permute(2, 0, 1).reshape(M, h * dh)


def segment_softmax(logits: torch.Tensor, segment: torch.Tensor, n_segments: int) -> torch.Tensor:
    """Softmax of logits (M, h) over the rows that share a segment id (M,) in [0, n_segments)."""
    idx = segment[:, None].expand_as(logits)
    # The max only stabilises exp (softmax is shift invariant), so it needs no gradient.
    mx = torch.full((n_segments, logits.shape[1]), -torch.inf, dtype=logits.dtype, device=logits.device)
    mx = mx.scatter_reduce(0, idx, logits.detach(), reduce="amax", include_self=True)
    e = (logits - mx[segment]).exp()
    den = torch.zeros_like(mx).index_add(0, segment, e)
    return e / den[segment]


class ChunkGeometry(NamedTuple):
    """Camera geometry of one query chunk, shared by every layer.

    n_uv (B, N, Qc, Z, 2), visible (B, N, Qc, Z); pairs (M, 3) rows (b, n, q) of every (batch item,
    camera, query) where at least one reference point is visible, in (b, n, q) order; pair_vis (M,)
    fraction of the query's reference points that camera sees; anchors (M2, 2) rows (pair, z) of the
    visible reference points of each pair, in pair order (only these are sampled: about half of a
    pillar's points fall outside a camera that sees the pillar); anchor_group_sizes: rows of `anchors`
    per (b, n), B*N ints.
    """

    n_uv: torch.Tensor
    visible: torch.Tensor
    pairs: torch.Tensor
    pair_vis: torch.Tensor
    anchors: torch.Tensor
    anchor_group_sizes: list[int]


def chunk_geometry(K, T_ego_cam, ref_ego, image_hw) -> ChunkGeometry:
    """ChunkGeometry for reference points ref_ego (Qc, Z, 3); K (B, N, 3, 3), T_ego_cam (B, N, 4, 4)."""
    n_uv, visible = project_reference_points(K, T_ego_cam, ref_ego, image_hw)
    B, N = visible.shape[:2]
    seen = visible.any(-1)  # (B, N, Qc)
    pairs = seen.nonzero()  # row-major: sorted by (b, n, q)
    vis_pair = visible[pairs[:, 0], pairs[:, 1], pairs[:, 2]]  # (M, Z)
    pair_vis = vis_pair.to(n_uv.dtype).mean(-1)
    anchors = vis_pair.nonzero()  # (M2, 2), sorted by pair, hence by (b, n)
    group = pairs[:, 0] * N + pairs[:, 1]
    anchor_group_sizes = torch.bincount(group[anchors[:, 0]], minlength=B * N).tolist()
    return ChunkGeometry(n_uv, visible, pairs, pair_vis, anchors, anchor_group_sizes)


# --------------------------------------------------------------------------------------------- layers


class PerImageDeformableAttention(nn.Module):
    """Each query samples every camera that sees it at learned offsets around its projected reference
    points; returns one value per (query, camera) pair.

    Offsets are in normalised image coordinates times `offset_scale` (resolution independent: the same
    weights sample the same part of the image at 320x512 and 576x1024). They depend on the query only,
    so one prediction serves all cameras.
    """

    def __init__(self, in_channels: int, dim: int, heads: int, anchors: int, points: int, offset_scale: float):
        super().__init__()
        if dim % heads:
            raise ValueError(f"lifting dim {dim} is not divisible by heads {heads}")
        self.dim, self.heads, self.anchors, self.points = dim, heads, anchors, points
        self.offset_scale = offset_scale
        self.value_proj = nn.Conv2d(in_channels, dim, 1)
        self.sampling_offsets = nn.Linear(dim, heads * anchors * points * 2)
        self.attention_weights = nn.Linear(dim, heads * anchors * points)
        self._reset()

    def _reset(self):
        # Deformable-DETR start: no dependence on the query, each head looks in its own direction at
        # radii 1..points (x offset_scale), and uniform weights over the visible samples.
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.heads, dtype=torch.float64) * (2 * math.pi / self.heads)
        dirs = torch.stack([theta.cos(), theta.sin()], -1)  # (h, 2)
        radii = torch.arange(1, self.points + 1, dtype=torch.float64)
        bias = dirs[:, None, None, :] * radii[None, None, :, None]  # (h, 1, P, 2)
        bias = bias.expand(self.heads, self.anchors, self.points, 2)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.reshape(-1).float())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)

    def values(self, feats: torch.Tensor) -> torch.Tensor:
        """feats (B, N, C, Hf, Wf) -> value maps (B, N, heads, dim/heads, Hf, Wf)."""
        B, N = feats.shape[:2]
        v = self.value_proj(feats.flatten(0, 1))
        return v.view(B, N, self.heads, self.dim // self.heads, *v.shape[-2:])

    def forward(self, query: torch.Tensor, values: torch.Tensor, geo: ChunkGeometry) -> torch.Tensor:
        """query (B, Qc, dim) (content + position), values (B, N, h, dh, Hf, Wf) -> (M, dim) per pair."""
        B, Qc, _ = query.shape
        N = values.shape[1]
        h, Z, P = self.heads, self.anchors, self.points
        b, n, q = geo.pairs.unbind(-1)
        offsets = self.sampling_offsets(query).view(B, Qc, h, Z, P, 2)[b, q] * self.offset_scale
        logits = self.attention_weights(query).view(B, Qc, h, Z, P)[b, q]
        vis = geo.visible[b, n, q]  # (M, Z)
        logits = logits.masked_fill(~vis[:, None, :, None], -torch.inf).flatten(2)
        # Softmax over the Z*P samples of each (pair, head), written out: torch.softmax over a last dim
        # of 8 is ~5x slower on CPU than these four vectorised passes.
        e = (logits - logits.detach().amax(-1, keepdim=True)).exp()
        weights = (e / e.sum(-1, keepdim=True)).view(-1, h, Z, P)  # (M, h, Z, P), zero on invisible points
        # Sample visible reference points only; their weights already sum to 1 per (pair, head).
        pair_i, z_i = geo.anchors.unbind(-1)
        # positions in float32: the learned offsets (an MLP output, bf16 under autocast) are added to the
        # float32 projections, not the projections rounded to the offsets' dtype
        loc = geo.n_uv[b[pair_i], n[pair_i], q[pair_i], z_i][:, None, None, :] + full_precision(offsets[pair_i, :, z_i])  # (M2, h, P, 2)
        w = weights[pair_i, :, z_i]  # (M2, h, P)
        out = query.new_zeros(geo.pairs.shape[0], self.dim)
        start = 0
        for g, size in enumerate(geo.anchor_group_sizes):  # one camera of one batch item at a time
            if size == 0:
                continue
            sl = slice(start, start + size)
            out.index_add_(0, pair_i[sl], deformable_sample(values[g // N, g % N], loc[sl], w[sl]).to(out.dtype))
            start += size
        return out


class CrossImageAttention(nn.Module):
    """Fuse per-camera values over the cameras that see each query (softmax over pairs of that query).

    logit = (W_q q) . (W_k v_c) / sqrt(dh) + log(visible fraction of camera c); W_q starts at zero so
    the layer starts as the visibility-weighted mean of the cameras that see the point. Queries seen by
    no camera get zeros before the output projection.
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.dim, self.heads = dim, heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)
        nn.init.zeros_(self.q_proj.weight)
        nn.init.zeros_(self.q_proj.bias)

    def forward(self, query: torch.Tensor, pair_values: torch.Tensor, geo: ChunkGeometry) -> torch.Tensor:
        """query (B, Qc, dim), pair_values (M, dim) -> fused (B, Qc, dim)."""
        B, Qc, D = query.shape
        h, dh = self.heads, D // self.heads
        M = pair_values.shape[0]
        seg = geo.pairs[:, 0] * Qc + geo.pairs[:, 2]
        qh = self.q_proj(query).reshape(B * Qc, h, dh)[seg]
        kh = self.k_proj(pair_values).view(M, h, dh)
        logits = (qh * kh).sum(-1) / math.sqrt(dh) + geo.pair_vis.log()[:, None]
        alpha = segment_softmax(logits, seg, B * Qc)  # (M, h)
        weighted = alpha[..., None] * pair_values.view(M, h, dh)
        fused = weighted.new_zeros(B * Qc, h, dh).index_add(0, seg, weighted)
        return self.out_proj(fused.view(B, Qc, D))


class LiftingSet(nn.Module):
    """One set: per-image + cross-image attention, residual + LayerNorm, FFN + residual + LayerNorm."""

    def __init__(self, in_channels: int, dim: int, heads: int, anchors: int, points: int, ffn_dim: int,
                 offset_scale: float):
        super().__init__()
        self.per_image = PerImageDeformableAttention(in_channels, dim, heads, anchors, points, offset_scale)
        self.cross_image = CrossImageAttention(dim, heads)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.GELU(), nn.Linear(ffn_dim, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, q: torch.Tensor, pos: torch.Tensor, values: torch.Tensor, geo: ChunkGeometry) -> torch.Tensor:
        qp = q + pos  # sampling and camera weighting see the absolute position at every layer
        fused = self.cross_image(qp, self.per_image(qp, values, geo), geo)
        q = self.norm1(q + fused)
        return self.norm2(q + self.ffn(q))


# --------------------------------------------------------------------------------------------- queries


def grid_queries(grid: GridSpec) -> dict[str, torch.Tensor]:
    """Dense queries at every cell centre, flattened in (ix, iy, iz) order (Q = Sx*Sy*Sz).

    ref_ego (Q, 1, 3) float32; n_pos (Q, 3) normalised cell-centre coords; axis_mask (Q, 3) ones;
    plane (Q,) = -1 (no plane embedding); plane_cell (Q, 3) flat cell index in P_xy, P_xz, P_yz.
    """
    Sx, Sy, Sz = grid.shape
    ix, iy, iz = torch.meshgrid(torch.arange(Sx), torch.arange(Sy), torch.arange(Sz), indexing="ij")
    ix, iy, iz = ix.reshape(-1), iy.reshape(-1), iz.reshape(-1)
    centres = torch.from_numpy(cell_centers_ego(grid).reshape(-1, 1, 3)).float()
    g = torch.stack([ix, iy, iz], -1).double() + 0.5
    return dict(
        ref_ego=centres,
        n_pos=grid_to_normalized(g, grid).float(),
        axis_mask=torch.ones(ix.numel(), 3),
        plane=torch.full((ix.numel(),), -1, dtype=torch.long),
        plane_cell=torch.stack([ix * Sy + iy, ix * Sz + iz, iy * Sz + iz], -1),
    )


def pillar_queries(grid: GridSpec, n_anchors: int) -> dict[str, torch.Tensor]:
    """Plane queries: P_xy cells (ix, iy), then P_xz (ix, iz), then P_yz (iy, iz); Q = SxSy + SxSz + SySz.

    Each query's n_anchors reference points lie on its cell's orthogonal axis at grid coordinates
    (k + 0.5) * S / n_anchors, k = 0..n_anchors-1 (uniform in contracted space, so the far outer cells
    get fewer points), mapped to ego metres. Same keys as grid_queries; plane_cell[:, p] is -1 where the
    query does not belong to plane p.
    """
    S = grid.shape
    refs, n_pos, masks, planes, cells = [], [], [], [], []
    for p in range(3):
        (ra, ca), oa = PLANE_AXES[p], PLANE_NORMALS[p]
        ir, ic = torch.meshgrid(torch.arange(S[ra]), torch.arange(S[ca]), indexing="ij")
        ir, ic = ir.reshape(-1), ic.reshape(-1)
        nq = ir.numel()
        g = torch.zeros(nq, n_anchors, 3, dtype=torch.float64)
        g[..., ra] = ir[:, None] + 0.5
        g[..., ca] = ic[:, None] + 0.5
        g[..., oa] = (torch.arange(n_anchors, dtype=torch.float64) + 0.5) * S[oa] / n_anchors
        refs.append(grid_to_ego(g, grid).float())
        npos = grid_to_normalized(g[:, 0], grid).float()
        npos[:, oa] = 0.0
        n_pos.append(npos)
        m = torch.ones(nq, 3)
        m[:, oa] = 0.0
        masks.append(m)
        planes.append(torch.full((nq,), p, dtype=torch.long))
        c = torch.full((nq, 3), -1, dtype=torch.long)
        c[:, p] = ir * S[ca] + ic
        cells.append(c)
    return dict(ref_ego=torch.cat(refs), n_pos=torch.cat(n_pos), axis_mask=torch.cat(masks),
                plane=torch.cat(planes), plane_cell=torch.cat(cells))


# --------------------------------------------------------------------------------------------- module


class TriplaneLifting(nn.Module):
    """Image features of N cameras -> Triplane (B, feat_dim, ...) for a fixed grid.

    cfg: a LiftingConfig (tritool.model.presets): variant, dim, heads, pillar_points, pillar_offsets,
    grid_offsets, sets, ffn_dim, pe_freqs, offset_scale, learned_queries, query_chunk, out_bias, out_gain,
    checkpoint.
    """

    def __init__(self, cfg, grid: GridSpec, in_channels: int, feat_dim: int):
        super().__init__()
        if cfg.variant not in VARIANTS:
            raise ValueError(f"lifting variant must be one of {VARIANTS}, got {cfg.variant!r}")
        self.cfg = cfg
        self.grid = grid
        self.feat_dim = feat_dim
        dim = cfg.dim
        anchors, offsets = (1, cfg.grid_offsets) if cfg.variant == "grid" else (cfg.pillar_points, cfg.pillar_offsets)
        queries = grid_queries(grid) if cfg.variant == "grid" else pillar_queries(grid, anchors)
        for k, v in queries.items():
            # Derived from the grid, not learned: rebuilt at construction, so not saved in checkpoints.
            self.register_buffer(k, v, persistent=False)
        counts = [torch.bincount(queries["plane_cell"][:, p][queries["plane_cell"][:, p] >= 0]) for p in range(3)]
        self.register_buffer("plane_count", torch.cat(counts).float(), persistent=False)
        self.plane_sizes = [int(c.numel()) for c in counts]
        self.pos_mlp = nn.Sequential(nn.Linear(6 * cfg.pe_freqs, dim), nn.GELU(), nn.Linear(dim, dim))
        # A plane-type embedding tells P_xy, P_xz and P_yz queries apart (pillar only); it is per
        # plane, not per camera, so camera count stays free.
        self.plane_embed = nn.Parameter(torch.randn(3, dim) * 0.02) if cfg.variant == "pillar" else None
        # Learned per-query content (TPVFormer's learnable queries): the sinusoidal position alone gives
        # every cell the same smooth function of its location to start from. Zero at the start.
        self.query_embed = nn.Parameter(torch.zeros(self.num_queries, dim)) if cfg.learned_queries else None
        self.sets = nn.ModuleList(
            LiftingSet(in_channels, dim, cfg.heads, anchors, offsets, cfg.ffn_dim, cfg.offset_scale)
            for _ in range(cfg.sets)
        )
        self.out_proj = nn.Linear(dim, feat_dim) if dim != feat_dim else nn.Identity()
        # Output LayerNorms start at bias out_bias (~1) and gain out_gain (<1): each plane feature is
        # ~ 1 + small, so the renderer's product f_xy*f_xz*f_yz starts near 1 and its gradient w.r.t.
        # each plane (the product of the other two) is ~1. Zero-mean planes would start the product at
        # ~gain^3 and starve all three planes of gradient.
        self.out_norm = nn.ModuleList(nn.LayerNorm(feat_dim) for _ in range(3))
        for ln in self.out_norm:
            nn.init.constant_(ln.weight, cfg.out_gain)
            nn.init.constant_(ln.bias, cfg.out_bias)

    @property
    def num_queries(self) -> int:
        return int(self.ref_ego.shape[0])

    def _run_chunk(self, s: int, e: int, values: list[torch.Tensor], K, T_ego_cam, image_hw,
                   sets: slice = slice(None), q0: torch.Tensor | None = None) -> torch.Tensor:
        """The layers self.sets[sets] (values: one per layer of them) on queries [s, e), from the positional
        queries or from the states q0 (B, Q, dim) -> (B, e - s, dim)."""
        B = K.shape[0]
        geo = chunk_geometry(K, T_ego_cam, self.ref_ego[s:e], image_hw)
        pos = self.pos_mlp(sinusoidal_encoding(self.n_pos[s:e], self.axis_mask[s:e], self.cfg.pe_freqs))
        if self.plane_embed is not None:
            pos = pos + self.plane_embed[self.plane[s:e]]
        pos = pos[None].expand(B, -1, -1)
        if q0 is not None:
            q = q0[:, s:e].to(pos.dtype)
        elif self.query_embed is not None:
            q = pos + self.query_embed[s:e].to(pos.dtype)
        else:
            q = pos
        for layer, v in zip(self.sets[sets], values):
            q = layer(q, pos, v, geo)
        return q

    def query_states(self, feats: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor,
                     image_hw: tuple[int, int], sets: int) -> torch.Tensor:
        """(B, Q, dim) state of every query after the first `sets` lifting sets, in query order: what
        `forward(..., start=(sets, states))` continues from (a policy that trains only the last sets caches it)."""
        K, T_ego_cam = full_precision(K), full_precision(T_ego_cam)
        values = [layer.per_image.values(feats) for layer in self.sets[:sets]]
        chunk = max(1, int(self.cfg.query_chunk))
        return torch.cat([self._run_chunk(s, min(self.num_queries, s + chunk), values, K, T_ego_cam, image_hw,
                                          slice(0, sets)) for s in range(0, self.num_queries, chunk)], 1)

    def forward(self, feats: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor,
                image_hw: tuple[int, int], start: tuple[int, torch.Tensor] | None = None) -> Triplane:
        """feats (B, N, C, Hf, Wf) spanning images of size image_hw = (H, W); K (B, N, 3, 3) for that size;
        T_ego_cam (B, N, 4, 4) -> Triplane xy (B, feat_dim, Sx, Sy), xz (B, feat_dim, Sx, Sz), yz (B, feat_dim, Sy, Sz).
        start = (k, states): run only sets k.. from the query states after set k-1 (`query_states(..., k)`)."""
        if feats.dim() != 5:
            raise ValueError(f"feats must be (B, N, C, Hf, Wf), got {tuple(feats.shape)}")
        B, N = feats.shape[:2]
        if K.shape != (B, N, 3, 3) or T_ego_cam.shape != (B, N, 4, 4):
            raise ValueError(f"K {tuple(K.shape)} / T_ego_cam {tuple(T_ego_cam.shape)} do not match feats (B={B}, N={N})")
        # Calibrations stay float32 whatever the features' dtype (bf16 under autocast): projection runs
        # in float32 (project_reference_points), so fit under autocast sees eval's geometry.
        K, T_ego_cam = full_precision(K), full_precision(T_ego_cam)
        first, q0 = start if start is not None else (0, None)
        run = slice(first, None)
        values = [layer.per_image.values(feats) for layer in self.sets[run]]  # query independent: once per forward
        dim = self.cfg.dim
        # plane sums accumulate up to Sz (grid) queries per cell: float32, whatever the query dtype
        sum_dtype = torch.promote_types(feats.dtype, torch.float32)
        sums = [torch.zeros(B, n, dim, dtype=sum_dtype, device=feats.device) for n in self.plane_sizes]
        chunk = max(1, int(self.cfg.query_chunk))
        use_ckpt = bool(self.cfg.checkpoint) and torch.is_grad_enabled()
        for s in range(0, self.num_queries, chunk):
            e = min(self.num_queries, s + chunk)
            if use_ckpt:
                from torch.utils.checkpoint import checkpoint

                q = checkpoint(self._run_chunk, s, e, values, K, T_ego_cam, image_hw, run, q0, use_reentrant=False)
            else:
                q = self._run_chunk(s, e, values, K, T_ego_cam, image_hw, run, q0)
            for p in range(3):
                cell = self.plane_cell[s:e, p]
                keep = cell >= 0
                if bool(keep.all()):
                    sums[p] = sums[p].index_add(1, cell, q.to(sum_dtype))
                elif bool(keep.any()):
                    sums[p] = sums[p].index_add(1, cell[keep], q[:, keep].to(sum_dtype))
        out = []
        offsets = np.cumsum([0] + self.plane_sizes)
        S = self.grid.shape
        shapes = [(S[r], S[c]) for r, c in PLANE_AXES]
        for p in range(3):
            mean = sums[p] / self.plane_count[offsets[p]:offsets[p + 1]][None, :, None]  # average along the collapsed axis
            plane = self.out_norm[p](self.out_proj(mean))  # (B, Si*Sj, feat_dim)
            out.append(plane.transpose(1, 2).reshape(B, self.feat_dim, *shapes[p]))
        return Triplane(*out)
