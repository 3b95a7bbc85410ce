"""Geometry in float32 under bf16 autocast (issue 14 item 5): projection, visibility, rays, grid mapping and
sample positions equal the float32 ones whatever the autocast state; only features and MLPs go low.

CPU autocast lowers matmul / linear / conv to bf16 as CUDA's does, and the encoder's conv output under
autocast is bf16 there too, so these tests reproduce on CPU what fit does under CUDA autocast: bf16 image
features (and, with FSQ, bf16 planes) next to float32 calibrations and rays.
"""

import math

import numpy as np
import pytest
import torch

import tritool.model.lifting as lifting_mod
from tritool.geometry.camera import R_WAYMOCAM_CVCAM, make_K
from tritool.geometry.grid import GridSpec
from tritool.geometry.se3 import make_T
from tritool.model.lifting import TriplaneLifting, deformable_sample, project_reference_points
from tritool.model.presets import LiftingConfig
from tritool.model.render import RenderConfig, Renderer
from tritool.model.render.features import sample_triplane_gather
from tritool.model.triplane import Triplane, sample_triplane

H, W = 320, 512  # the paper's image size: pixel coordinates up to 511 (bf16 steps of 2 there)
FX = 405.25  # bf16 rounds it to 406


def _autocast():
    return torch.autocast("cpu", dtype=torch.bfloat16)


def _T(yaw: float, t=(1.5, 0.0, 1.6)) -> np.ndarray:
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return make_T(Rz @ R_WAYMOCAM_CVCAM, t)


def _rig(n: int):
    """K (1, n, 3, 3) with fx = 405.25 at 320x512 and T (1, n, 4, 4) around the ego, float32."""
    K = np.stack([make_K(FX, FX, 255.5, 159.5)] * n)
    T = np.stack([_T(2 * math.pi * i / n + 0.1) for i in range(n)])
    return torch.tensor(K, dtype=torch.float32)[None], torch.tensor(T, dtype=torch.float32)[None]


def _pixels(n_uv: torch.Tensor) -> torch.Tensor:
    """grid_sample coordinates -> pixels (u, v) (inverse of n = (u + 0.5) / W * 2 - 1)."""
    size = torch.tensor([W, H], dtype=torch.float64)
    return (n_uv.double() + 1.0) / 2.0 * size - 0.5


def test_projection_hand_case_under_autocast():
    """A point at camera (x, y, z) = (2.5, -1, 10): u = 405.25 * 0.25 + 255.5 = 356.8125,
    v = 405.25 * -0.1 + 159.5 = 118.975; bf16 would give fx 406 and u on a grid of 2 px."""
    K, T = _rig(1)
    T = torch.tensor(_T(0.0), dtype=torch.float32)[None, None]
    # camera at ego (1.5, 0, 1.6) looking along +x: camera x right = -ego y, y down = -ego z
    ref = torch.tensor([[[1.5 + 10.0, -2.5, 1.6 + 1.0]]])
    for ctx in (torch.autocast("cpu", enabled=False), _autocast()):
        with ctx:
            n_uv, visible = project_reference_points(K, T, ref, (H, W))
        assert n_uv.dtype == torch.float32 and bool(visible.all())
        u, v = _pixels(n_uv)[0, 0, 0, 0].tolist()
        assert u == pytest.approx(356.8125, abs=1e-3) and v == pytest.approx(118.975, abs=1e-3)


def test_lifting_projection_and_visibility_equal_float32_under_autocast(monkeypatch):
    """TriplaneLifting.forward with bf16 features (what the encoder gives under autocast) projects every
    reference point to the float32 pixel (1e-3 px) with the same visibility."""
    grid = GridSpec.scaled(16, 16, 8, extent_xy=60.0, inner_extent_xy=24.0, z_lo=-3.0, z_mid=9.0, z_hi=25.0)
    cfg = LiftingConfig(variant="pillar", dim=16, heads=2, pillar_points=4, pillar_offsets=1, sets=1, ffn_dim=16,
                        pe_freqs=4, query_chunk=100_000)
    torch.manual_seed(0)
    lift = TriplaneLifting(cfg, grid, in_channels=8, feat_dim=8).eval()
    K, T = _rig(6)
    feats = torch.randn(1, 6, 8, 20, 32)
    seen = []
    real = lifting_mod.chunk_geometry

    def spy(*args, **kw):
        geo = real(*args, **kw)
        seen.append(geo)
        return geo

    monkeypatch.setattr(lifting_mod, "chunk_geometry", spy)
    with torch.no_grad():
        lift(feats, K, T, (H, W))
        with _autocast():
            lift(feats.bfloat16(), K, T, (H, W))
    ref, low = seen
    assert low.n_uv.dtype == torch.float32
    assert torch.equal(low.visible, ref.visible) and int(ref.visible.sum()) > 1000
    d = (_pixels(low.n_uv) - _pixels(ref.n_uv)).abs()[ref.visible]
    assert float(d.max()) <= 1e-3
    assert torch.equal(low.pairs, ref.pairs) and torch.equal(low.pair_vis, ref.pair_vis)


def test_deformable_sample_reads_bf16_values_at_float32_positions():
    """A bf16 value map (ramp value = column / 128) sampled at column 100.3 reads 100.3 / 128: the position
    is not rounded to bf16 (which would move it by up to 0.25 px at this width)."""
    Wf = 128
    value = (torch.arange(Wf, dtype=torch.float32) / Wf).view(1, 1, 1, Wf).expand(1, 1, 3, Wf).bfloat16()
    cols = torch.tensor([100.3, 37.61, 120.05])
    loc = torch.stack([(cols + 0.5) / Wf * 2 - 1, torch.zeros(3)], -1).view(3, 1, 1, 2)
    w = torch.ones(3, 1, 1)
    with _autocast():
        out = deformable_sample(value, loc, w)
    torch.testing.assert_close(out[:, 0].float(), cols / Wf, atol=1e-6, rtol=0)


@pytest.mark.parametrize("sampler", ["grid_sample", "gather"])
def test_triplane_sampling_of_bf16_planes_at_float32_positions(sampler):
    """bf16 planes (FSQ output under autocast) read at a float32 point give the float32 bilinear value."""
    sx, sy, sz = 96, 8, 4
    rows = torch.arange(sx, dtype=torch.float32)
    xy = (rows / 128).view(1, 1, sx, 1).expand(1, 1, sx, sy).bfloat16()  # value = x cell / 128, exact in bf16
    ones = [torch.ones(1, 1, sx, sz).bfloat16(), torch.ones(1, 1, sy, sz).bfloat16()]
    planes = Triplane(xy, *ones)
    gx = torch.tensor([70.3, 12.77, 90.01])  # x in cell units: cell centres at i + 0.5
    n = torch.stack([gx * 2 / sx - 1, torch.zeros(3), torch.zeros(3)], -1)[None]
    with _autocast(), torch.no_grad():
        f = sample_triplane(planes, n) if sampler == "grid_sample" else sample_triplane_gather(planes, n)
    torch.testing.assert_close(f[0, :, 0].float(), (gx - 0.5) / 128, atol=1e-6, rtol=0)


def test_renderer_sample_positions_equal_float32_under_autocast(monkeypatch):
    """render_image with bf16 planes under autocast evaluates the field at the float32 sample points
    (rays from float32 pixels and calibrations). Coarse samples only: importance samples follow the
    decoded density, which is the low-precision part."""
    grid = GridSpec.scaled(16, 16, 8, extent_xy=60.0, inner_extent_xy=24.0, z_lo=-3.0, z_mid=9.0, z_hi=25.0)
    torch.manual_seed(1)
    r = Renderer(RenderConfig(n_samples=8, n_importance=0), grid, feat_dim=4).eval()
    sx, sy, sz = grid.shape
    planes = Triplane(*(torch.rand(1, 4, a, b) + 0.5 for a, b in ((sx, sy), (sx, sz), (sy, sz))))
    K, T = _rig(1)
    h, w = 8, 512  # full width (u up to 511), few rows
    K = K.clone()
    K[..., 1, 2] = 3.5
    points = []
    real = Renderer.query

    def spy(self, planes, pts):
        points.append(pts.detach().clone())
        return real(self, planes, pts)

    monkeypatch.setattr(Renderer, "query", spy)
    with torch.no_grad():
        r.render_image(planes, K[0], T[0], h, w)
        n_ref = len(points)
        with _autocast():
            r.render_image(Triplane(*(p.bfloat16() for p in planes)), K[0], T[0], h, w)
    ref, low = points[:n_ref], points[n_ref:]
    assert len(ref) == len(low) == 1
    assert low[0].dtype == torch.float32
    torch.testing.assert_close(low[0], ref[0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("fsq", [None, [5, 3]])
def test_autoencoder_step_under_autocast_matches_float32_geometry(fsq):
    """The whole model, forward and backward under bf16 autocast (fit's CUDA path, on CPU): it runs, its
    gradients are finite, and its output is close to the float32 one (only features/MLPs are bf16)."""
    from tritool.model.autoencoder import TriplaneAutoencoder
    from tritool.model.presets import get_preset
    from tritool.model.render.rays import camera_rays, sample_random_pixels

    over = ["grid.sx=8", "grid.sy=8", "grid.sz=4", "feat_dim=8", "encoder.out_channels=8", "encoder.width=8",
            "lifting.dim=8", "lifting.heads=2", "lifting.ffn_dim=16", "lifting.pillar_points=2", "render.n_samples=8",
            "render.stratified=false", "image_hw=[16,24]"]
    torch.manual_seed(0)
    model = TriplaneAutoencoder(get_preset("cpu-small", over + ([f"fsq_levels={fsq}"] if fsq else [])))
    K = torch.tensor(make_K(12.0, 12.0, 11.5, 7.5), dtype=torch.float32).expand(1, 3, 3, 3)
    T = torch.tensor(np.stack([_T(2 * math.pi * i / 3) for i in range(3)]), dtype=torch.float32)[None]
    images = torch.rand(1, 3, 3, 16, 24)
    uv = sample_random_pixels(16, 24, 64, generator=torch.Generator().manual_seed(0))
    o, d = camera_rays(K[0, :1], T[0, :1], uv[None])
    out32 = model(images, K, T, o, d)
    with _autocast():
        out16 = model(images, K, T, o, d)
    out16["rgb"].float().mean().backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)
    assert out16["rgb"].dtype == torch.float32
    torch.testing.assert_close(out16["rgb"], out32["rgb"], atol=0.03, rtol=0)
