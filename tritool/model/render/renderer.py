"""Triplane volume renderer (SPEC §4, paper §3.3): rays -> samples uniform in grid space -> triplane
features (product of three bilinear samples) -> decoder -> alpha compositing (+ background).

Memory is bounded twice: rays are processed `ray_chunk` at a time, and inside a chunk the field is queried
`point_chunk` points at a time. The per-point features (points x D_f: 1.3M x 192 floats = 1 GB for the
paper's 20k rays x 64 samples, several times over for the three plane samples, their product and the MLP)
are the big tensors. With grad enabled and `checkpoint=True` each point chunk keeps only its inputs and
rgb/density for backward and recomputes the rest there (one extra field forward); without it backward
would hold every chunk's features at once, so chunking alone would not bound training memory.
The plane sampler "gather" (render/features.py) is `sample_triplane` with a CPU-fast backward; "grid_sample"
calls `sample_triplane` itself.

Precision: rays, box intersection, sample depths and points, the grid mapping, the bilinear sampling of
the planes and compositing run in (at least) float32 whatever the autocast state
(tritool.model.precision); only the decoder and background MLPs run in the autocast dtype.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
from torch.utils.checkpoint import checkpoint

from tritool.geometry.grid import GridSpec, ego_to_normalized
from tritool.model.render.decoder import BackgroundMLP, TriplaneDecoder
from tritool.model.render.features import PLANE_SAMPLERS, plane_table, triplane_features
from tritool.model.render.marcher import composite
from tritool.model.render.rays import camera_rays, image_pixels
from tritool.model.precision import float32_geometry, full_precision
from tritool.model.render.sampler import merge_samples, sample_importance, sample_uniform_grid
from tritool.model.triplane import Triplane, inside_box


@dataclass
class RenderConfig:
    n_samples: int = 32  # coarse samples per ray, uniform in grid space
    n_importance: int = 0  # extra inverse-CDF samples from the coarse weights (0: single pass)
    near: float = 0.3  # metres of camera depth before the first sample
    decoder_hidden: int = 64
    decoder_layers: int = 2
    density_activation: str = "softplus"  # or "trunc_exp"
    init_density: float = 0.05  # per metre, every point at initialisation
    background: bool = True  # direction MLP for leftover transmittance; False: black
    background_hidden: int = 32
    background_freqs: int = 4
    stratified: bool = True  # jitter samples inside their bins in training mode (never in eval)
    ray_chunk: int = 8192  # rays per chunk (summed over the batch)
    point_chunk: int = 1 << 15  # field queries per chunk (summed over the batch); ~25 MB of D=192 features
    checkpoint: bool = True  # recompute field chunks in backward instead of storing their features
    plane_sampler: str = "gather"  # "gather" (embedding_bag, fast on CPU) or "grid_sample" (sample_triplane)


class Renderer(nn.Module):
    """Renders rays against a batch of triplanes.

    forward(planes, origins (B, R, 3), dirs (B, R, 3)) -> dict(rgb (B, R, 3) in [0, 1], depth (B, R) expected
    camera depth in metres, opacity (B, R) accumulated alpha). Rays are in the ego frame with dirs of unit
    camera z (tritool.geometry.camera.pixel_rays), so t is camera depth; depth puts the unabsorbed part of a
    ray at its box exit (rays missing the box: depth 0, opacity 0, rgb = background). Stratified jitter is on
    in `train()` mode when cfg.stratified.
    """

    def __init__(self, cfg: RenderConfig, grid: GridSpec, feat_dim: int):
        super().__init__()
        if cfg.plane_sampler not in PLANE_SAMPLERS:
            raise ValueError(f"plane_sampler {cfg.plane_sampler!r} not in {PLANE_SAMPLERS}")
        self.cfg = cfg
        self.grid = grid
        self.feat_dim = feat_dim
        self.decoder = TriplaneDecoder(feat_dim, cfg.decoder_hidden, cfg.decoder_layers, cfg.density_activation,
                                       cfg.init_density)
        self.background = BackgroundMLP(cfg.background_hidden, cfg.background_freqs) if cfg.background else None

    # ---- field -------------------------------------------------------------------------------------------
    def _field_chunk(self, planes: Triplane, tables, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        points = full_precision(points)
        with float32_geometry(points.device):
            n = ego_to_normalized(points, self.grid)
            features = triplane_features(planes, n, self.cfg.plane_sampler, tables)
        rgb, sigma = self.decoder(features)  # the autocast dtype, if any
        # Points outside the box read zero features, which still decode to the bias density: cut them.
        return full_precision(rgb), full_precision(sigma) * inside_box(n)

    def query(self, planes: Triplane, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Field at ego points (B, M, 3) -> rgb (B, M, 3), sigma (B, M); chunked (and checkpointed with grad)."""
        B, M, _ = points.shape
        step = max(1, self.cfg.point_chunk // B)
        use_ckpt = self.cfg.checkpoint and torch.is_grad_enabled() and M > step
        # channels-last tables once per call, shared by every chunk (their backward is one permute)
        tables = tuple(plane_table(p) for p in planes) if self.cfg.plane_sampler == "gather" else None
        rgbs, sigmas = [], []
        for i in range(0, M, step):
            p = points[:, i : i + step]
            if use_ckpt:
                rgb, sigma = checkpoint(self._field_chunk, planes, tables, p, use_reentrant=False)
            else:
                rgb, sigma = self._field_chunk(planes, tables, p)
            rgbs.append(rgb)
            sigmas.append(sigma)
        if len(rgbs) == 1:
            return rgbs[0], sigmas[0]
        return torch.cat(rgbs, dim=1), torch.cat(sigmas, dim=1)

    def _query_samples(self, planes: Triplane, origins: torch.Tensor, dirs: torch.Tensor, t: torch.Tensor):
        """Field at samples t (B, R, S) along rays -> rgb (B, R, S, 3), sigma (B, R, S)."""
        B, R, S = t.shape
        with float32_geometry(origins.device):
            points = origins[:, :, None, :] + t[..., None] * dirs[:, :, None, :]
        rgb, sigma = self.query(planes, points.reshape(B, R * S, 3))
        return rgb.reshape(B, R, S, 3), sigma.reshape(B, R, S)

    # ---- rays --------------------------------------------------------------------------------------------
    def _render_chunk(self, planes: Triplane, origins: torch.Tensor, dirs: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        jitter = self.training and cfg.stratified
        geometry = float32_geometry(origins.device)
        with geometry:
            samples = sample_uniform_grid(origins, dirs, self.grid, cfg.n_samples, cfg.near, stratified=jitter)
        rgb, sigma = self._query_samples(planes, origins, dirs, samples.t)
        t, edges = samples.t, samples.edges
        # unabsorbed light comes from the box exit; rays that miss the box report depth 0 (no surface)
        t_bg = torch.where(samples.hit, samples.t_far, torch.zeros_like(samples.t_far))
        if cfg.n_importance > 0:
            with geometry:
                coarse = composite(sigma, rgb, edges, t, t_bg)
                t_fine = sample_importance(edges, coarse.weights, cfg.n_importance, stratified=jitter)
            rgb_f, sigma_f = self._query_samples(planes, origins, dirs, t_fine)
            with geometry:
                t, edges, order = merge_samples(t, t_fine, samples.t_near, samples.t_far)
            sigma = torch.cat([sigma, sigma_f], dim=-1).gather(-1, order)
            rgb = torch.cat([rgb, rgb_f], dim=-2).gather(-2, order[..., None].expand(*order.shape, 3))
        with geometry:
            comp = composite(sigma, rgb, edges, t, t_bg)
        leftover = (1.0 - comp.opacity)[..., None]
        out_rgb = comp.rgb
        if self.background is not None:
            out_rgb = out_rgb + leftover * self.background(dirs)
        return {"rgb": out_rgb, "depth": comp.depth, "opacity": comp.opacity}

    def forward(self, planes: Triplane, origins: torch.Tensor, dirs: torch.Tensor, chunk: int | None = None
                ) -> dict[str, torch.Tensor]:
        B, R, _ = origins.shape
        origins, dirs = full_precision(origins), full_precision(dirs)
        step = max(1, (chunk or self.cfg.ray_chunk) // B)
        parts = [self._render_chunk(planes, origins[:, i : i + step], dirs[:, i : i + step]) for i in range(0, R, step)]
        if len(parts) == 1:
            return parts[0]
        return {k: torch.cat([p[k] for p in parts], dim=1) for k in parts[0]}

    def render_image(self, planes: Triplane, K: torch.Tensor, T_ego_cam: torch.Tensor, H: int, W: int,
                     chunk: int | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Full images, chunked over rays.

        K (B, 3, 3), T_ego_cam (B, 4, 4) -> rgb (B, 3, H, W), depth (B, H, W), opacity (B, H, W); also
        K (B, N, 3, 3), T (B, N, 4, 4) for N cameras per triplane -> (B, N, 3, H, W), (B, N, H, W), (B, N, H, W).
        Call under torch.no_grad() for evaluation: chunking bounds memory only without a graph to keep.
        """
        cams = K.shape[:-2]  # (B,) or (B, N)
        B = cams[0]
        # pixel coordinates in float32 (or the planes' float64), never bf16: 511 is not a bf16 number
        uv = image_pixels(H, W, device=K.device, dtype=full_precision(planes.xy[:0]).dtype).expand(*cams, H * W, 2)
        origins, dirs = camera_rays(K, T_ego_cam, uv)
        out = self(planes, origins.reshape(B, -1, 3), dirs.reshape(B, -1, 3), chunk=chunk)
        rgb = out["rgb"].reshape(*cams, H, W, 3).movedim(-1, -3)
        return rgb, out["depth"].reshape(*cams, H, W), out["opacity"].reshape(*cams, H, W)


def render_image(renderer: Renderer, planes: Triplane, K: torch.Tensor, T_ego_cam: torch.Tensor, H: int, W: int,
                 chunk: int | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Function form of Renderer.render_image (same shapes)."""
    return renderer.render_image(planes, K, T_ego_cam, H, W, chunk)
