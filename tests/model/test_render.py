"""Renderer: ray/box, grid-space sampling, compositing against closed forms, chunking, background."""

import math

import numpy as np
import pytest
import torch

from tritool.geometry.grid import AxisSpec, GridSpec, ego_to_grid
from tritool.model.render import RenderConfig, Renderer, composite, ray_box_intersection, sample_uniform_grid
from tritool.model.render.features import sample_triplane_gather
from tritool.model.render.rays import camera_rays, gather_pixels, image_pixels, sample_patches, sample_random_pixels
from tritool.model.render.sampler import sample_importance
from tritool.model.triplane import Triplane, sample_triplane



def _rays(origins, dirs, dtype=torch.float64):
    o = torch.tensor(origins, dtype=dtype).reshape(1, -1, 3)
    d = torch.tensor(dirs, dtype=dtype).reshape(1, -1, 3)
    return o, d


def _metre_grid(half_x=10, half_y=10, half_z=4) -> GridSpec:
    """Linear 1 m cells: x in [-10, 10] (20 cells), y likewise, z in [-4, 4] (8 cells)."""
    return GridSpec(AxisSpec((0.0, 2.0 * half_x), (-half_x, half_x)), AxisSpec((0.0, 2.0 * half_y), (-half_y, half_y)),
                    AxisSpec((0.0, 2.0 * half_z), (-half_z, half_z)))


def _planes(grid: GridSpec, D: int, fill=1.0, dtype=torch.float64) -> Triplane:
    sx, sy, sz = grid.shape
    return Triplane(*(torch.full((1, D, a, b), fill, dtype=dtype) for a, b in ((sx, sy), (sx, sz), (sy, sz))))


def _set_constant_density(renderer: Renderer, sigma: float, rgb_logit: float = 0.0):
    """Decoder ignoring its input: density sigma (softplus^-1 bias), colour sigmoid(rgb_logit)."""
    with torch.no_grad():
        for p in renderer.decoder.parameters():
            p.zero_()
        renderer.decoder.out.bias[:3] = rgb_logit
        renderer.decoder.out.bias[3] = math.log(math.expm1(sigma))


# ---- ray / box ---------------------------------------------------------------------------------------------

def test_ray_box_entry_exit_hand_computed():
    grid = GridSpec.paper()  # box x, y in [-180, 180], z in [-3, 45]
    o, d = _rays([[0, 0, 1.5], [-200, 0, 0], [-200, 0, 0], [0, 0, 50], [0, 0, 0]],
                 [[1, 0, 0.5], [1, 0, 0], [-1, 0, 0], [1, 0, 0], [0.5, -1, 0]])
    t_near, t_far, hit = ray_box_intersection(o, d, grid, near=0.3)
    # 1: starts inside, leaves through the top z = 45 at t = (45 - 1.5) / 0.5 = 87 (x = 87 < 180 then)
    # 2: enters x = -180 at t = 20, leaves x = 180 at t = 380
    # 3: points away; 4: above the box, parallel to its top; 5: leaves y = -180 at t = 180
    assert hit.tolist() == [[True, True, False, False, True]]
    assert t_near[0].tolist() == pytest.approx([0.3, 20.0, 0.3, 0.3, 0.3])
    assert t_far[0].tolist() == pytest.approx([87.0, 380.0, 0.3, 0.3, 180.0])


# ---- sampling in grid space -------------------------------------------------------------------------------

def test_samples_uniform_in_grid_space_hand_checked():
    grid = GridSpec.paper()  # x: g = 48 + x inside |x| <= 36 (1 m cells), g = 84 + (x - 36) / 12 beyond
    o, d = _rays([[0, 0, 0]], [[1, 0, 0]])
    s = sample_uniform_grid(o, d, grid, n_samples=4, near=0.0)
    # the ray runs from g_x = 48 to 96 (48 cells): edges every 12 cells, samples at the bin centres
    assert s.edges[0, 0].tolist() == pytest.approx([0.0, 12.0, 24.0, 36.0, 180.0])
    assert s.t[0, 0].tolist() == pytest.approx([6.0, 18.0, 30.0, 108.0])  # g 54, 66, 78, 90
    g = ego_to_grid(o[:, :, None] + s.t[..., None] * d[:, :, None], grid)[0, 0]
    assert g[:, 0].tolist() == pytest.approx([54.0, 66.0, 78.0, 90.0])


def test_samples_equal_grid_arclength_on_a_bent_ray():
    """A ray crossing the inner/outer knots of x, y and z: every bin has the same grid-space path length."""
    grid = GridSpec.paper()
    o, d = _rays([[1.5, 0.5, 1.6]], [[1.0, 0.6, 0.12]])
    n = 16
    s = sample_uniform_grid(o, d, grid, n_samples=n, near=0.3)
    e = s.edges[0, 0]
    # measured independently: polyline through 20k points per bin (chords cutting a knot: ~3e-6 relative)
    sub = e[:-1, None] + (e[1:] - e[:-1])[:, None] * torch.linspace(0, 1, 20_001, dtype=e.dtype)
    g = ego_to_grid(o[0, 0] + sub[..., None] * d[0, 0], grid)
    lengths = (g[:, 1:] - g[:, :-1]).norm(dim=-1).sum(dim=-1)
    assert torch.allclose(lengths, lengths.mean().expand(n), rtol=1e-5)
    # far space gets few samples: bins in the 12 m/cell region are ~12x longer in metres than inner ones
    widths = e[1:] - e[:-1]
    assert widths[-1] / widths[0] > 8


def test_stratified_samples_stay_inside_their_bins():
    grid = GridSpec.scaled(32, 32, 16)
    o, d = _rays([[0, 0, 1.0]] * 3, [[1, 0.2, 0.0], [-0.3, 1, 0.1], [0.5, -0.5, -0.05]])
    s = sample_uniform_grid(o, d, grid, 8, near=0.3, stratified=True, generator=torch.Generator().manual_seed(0))
    assert bool(((s.t >= s.edges[..., :-1]) & (s.t <= s.edges[..., 1:])).all())


def test_importance_samples_land_in_the_weighted_bin():
    edges = torch.tensor([[[0.0, 1.0, 2.0, 3.0, 4.0]]])
    weights = torch.tensor([[[0.0, 0.0, 1.0, 0.0]]])
    t = sample_importance(edges, weights, 16)
    assert t.shape == (1, 1, 16)
    inside = (t > 2.0) & (t < 3.0)
    assert inside.sum() >= 15  # the 1e-5 floor leaves the other bins ~4e-5 of the mass
    assert bool((t[..., 1:] >= t[..., :-1]).all())


# ---- compositing --------------------------------------------------------------------------------------------

def test_constant_density_matches_analytic_transmittance():
    grid = GridSpec.paper()
    o, d = _rays([[0, 0, 1.5], [2, 1, 1.5]], [[1, 0, 0.02], [-0.4, 1, 0.1]])
    s = sample_uniform_grid(o, d, grid, 32, near=0.3)
    sigma = 0.05
    comp = composite(torch.full_like(s.t, sigma), torch.rand(*s.t.shape, 3, dtype=s.t.dtype), s.edges, s.t, s.t_far)
    expected_T = torch.exp(-sigma * (s.edges[..., :-1] - s.t_near[..., None]))
    assert torch.allclose(comp.transmittance, expected_T, rtol=1e-12, atol=1e-14)
    expected_opacity = 1 - torch.exp(-sigma * (s.t_far - s.t_near))
    assert torch.allclose(comp.opacity, expected_opacity, rtol=1e-12)
    assert torch.allclose(comp.weights.sum(-1), expected_opacity, rtol=1e-12)


def test_renderer_constant_density_opacity_and_background():
    grid = _metre_grid()
    r = Renderer(RenderConfig(n_samples=24, near=0.3), grid, feat_dim=4).double().eval()
    _set_constant_density(r, sigma=0.2, rgb_logit=0.0)
    o, d = _rays([[0, 0, 0], [0, 0, 0]], [[1, 0, 0], [0.6, 0.8, 0.1]])
    out = r(_planes(grid, 4), o, d)
    # ray 1: box exit x = 10 -> length 9.7 m; ray 2: exits z = 4 at t = 40?, y = 10 at t = 12.5, x = 10 at 16.7
    lengths = torch.tensor([[10.0 - 0.3, 12.5 - 0.3]], dtype=torch.float64)
    opacity = 1 - torch.exp(-0.2 * lengths)
    assert torch.allclose(out["opacity"], opacity, rtol=1e-10)
    bg = r.background(d)
    assert torch.allclose(out["rgb"], opacity[..., None] * 0.5 + (1 - opacity[..., None]) * bg, rtol=1e-10)


def test_expected_depth_of_an_opaque_wall():
    """P_xy is 1 on the cells x >= 5 m (0 before); a decoder with density softplus(200 f - 20) turns the
    bilinear ramp between the cell centres x = 4.5 and 5.5 into a wall. The renderer's expected depth must
    match a 200k-step quadrature of the same density along the ray (4.6879 m) to 5 mm, with 256 coarse samples
    (3.8 cm bins; measured error 1.6 mm) and with 32 coarse + 64 importance samples (measured 2e-5 m)."""
    grid = _metre_grid()
    D = 1
    planes = _planes(grid, D)
    planes.xy[0, 0, :15] = 0.0  # x cells 0..14 span x in [-10, 5)
    r = Renderer(RenderConfig(n_samples=256, n_importance=0, near=0.3, background=False), grid, D).double().eval()
    with torch.no_grad():
        for p in r.decoder.parameters():
            p.zero_()
        r.decoder.hidden[0].weight[0, 0] = 1.0  # unit 0 carries f through both ReLU layers
        r.decoder.hidden[2].weight[0, 0] = 1.0
        r.decoder.out.weight[3, 0] = 200.0
        r.decoder.out.bias[3] = -20.0
    o, d = _rays([[0, 0, 0.2]], [[1, 0, 0]])
    out = r(planes, o, d)

    x = np.linspace(0.3, 10.0, 200_001)
    f = np.clip(x - 4.5, 0, 1)
    sig = np.logaddexp(0, 200 * f - 20)
    tau = np.concatenate([[0], np.cumsum(0.5 * (sig[1:] + sig[:-1]) * np.diff(x))])
    T = np.exp(-tau)
    depth_ref = np.sum(0.5 * (x[1:] * sig[1:] * T[1:] + x[:-1] * sig[:-1] * T[:-1]) * np.diff(x)) + T[-1] * 10.0
    assert 4.5 < depth_ref < 5.0
    assert out["opacity"].item() == pytest.approx(1.0, abs=1e-6)
    assert out["depth"].item() == pytest.approx(depth_ref, abs=0.005)

    # the importance pass reaches the same depth from far fewer coarse samples
    r.cfg.n_samples, r.cfg.n_importance = 32, 64
    out2 = r(planes, o, d)
    assert out2["depth"].item() == pytest.approx(depth_ref, abs=0.005)


# ---- features, chunking, background, images ----------------------------------------------------------------

def test_gather_sampler_matches_sample_triplane_values_and_grads():
    torch.manual_seed(0)
    leaves = [torch.randn(2, 5, a, b, dtype=torch.float64, requires_grad=True) for a, b in ((6, 7), (6, 4), (7, 4))]
    planes = Triplane(*leaves)
    n = torch.rand(2, 300, 3, dtype=torch.float64) * 2.4 - 1.2  # some points outside the box
    n[0, :5] = torch.tensor([[-1, -1, -1], [1, 1, 1], [0, 0, 0], [1.0, -1.0, 0.25], [-1.1, 0.3, 0.3]])
    ref, fast = sample_triplane(planes, n), sample_triplane_gather(planes, n)
    assert torch.allclose(fast, ref, atol=1e-13)
    g = torch.randn_like(ref)
    for a, b in zip(torch.autograd.grad(ref, leaves, g), torch.autograd.grad(fast, leaves, g)):
        assert torch.allclose(a, b, atol=1e-13)


@pytest.mark.parametrize("sampler", ["gather", "grid_sample"])
def test_chunked_equals_unchunked_with_grads(sampler):
    torch.manual_seed(1)
    grid = GridSpec.scaled(16, 16, 8)
    sx, sy, sz = grid.shape
    leaves = [(torch.randn(2, 8, a, b, dtype=torch.float64) * 0.3 + 1).requires_grad_() for a, b in
              ((sx, sy), (sx, sz), (sy, sz))]
    o = torch.tensor([1.5, 0, 1.6], dtype=torch.float64).expand(2, 50, 3)
    d = torch.randn(2, 50, 3, dtype=torch.float64)
    results = []
    for ray_chunk, point_chunk, ckpt in ((10_000, 1 << 20, False), (14, 22, True)):
        cfg = RenderConfig(n_samples=12, n_importance=6, ray_chunk=ray_chunk, point_chunk=point_chunk,
                           checkpoint=ckpt, stratified=False, plane_sampler=sampler)
        torch.manual_seed(2)
        r = Renderer(cfg, grid, 8).double().train()
        out = r(Triplane(*leaves), o, d)
        loss = out["rgb"].sum() + out["depth"].sum() * 1e-2 + out["opacity"].sum()
        grads = torch.autograd.grad(loss, leaves + list(r.decoder.parameters()))
        results.append((out, grads))
    (a, ga), (b, gb) = results
    for k in ("rgb", "depth", "opacity"):
        assert torch.allclose(a[k], b[k], rtol=1e-10, atol=1e-12)
    for x, y in zip(ga, gb):
        assert torch.allclose(x, y, rtol=1e-9, atol=1e-12)


def test_background_fills_rays_that_miss_the_box():
    grid = _metre_grid()
    r = Renderer(RenderConfig(n_samples=8), grid, feat_dim=4).double().eval()
    o, d = _rays([[-20, 0, 0], [0, 0, 10]], [[-1, 0.1, 0], [0, 1, 0.2]])  # behind it / above it, looking away
    out = r(_planes(grid, 4), o, d)
    assert out["opacity"].abs().max().item() == 0.0
    assert out["depth"].abs().max().item() == 0.0
    assert torch.equal(out["rgb"], r.background(d))
    r_black = Renderer(RenderConfig(n_samples=8, background=False), grid, feat_dim=4).double().eval()
    assert r_black(_planes(grid, 4), o, d)["rgb"].abs().max().item() == 0.0


def test_render_image_matches_rays_and_camera_layout():
    grid = GridSpec.scaled(16, 16, 8)
    torch.manual_seed(3)
    r = Renderer(RenderConfig(n_samples=8, ray_chunk=37), grid, feat_dim=4).eval()
    sx, sy, sz = grid.shape
    planes = Triplane(*(torch.rand(1, 4, a, b) + 0.5 for a, b in ((sx, sy), (sx, sz), (sy, sz))))
    K = torch.tensor([[[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]]])
    T = torch.eye(4)[None]
    T[0, :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera looks along ego +x
    T[0, :3, 3] = torch.tensor([1.0, 0.0, 1.5])
    with torch.no_grad():
        rgb, depth, opacity = r.render_image(planes, K, T, 6, 8)
        uv = image_pixels(6, 8)[None]
        o, d = camera_rays(K, T, uv)
        ref = r(planes, o, d)
        rgb_n, depth_n, _ = r.render_image(planes, K[:, None].expand(1, 2, 3, 3), T[:, None].expand(1, 2, 4, 4), 6, 8)
    assert rgb.shape == (1, 3, 6, 8) and depth.shape == (1, 6, 8) and opacity.shape == (1, 6, 8)
    assert torch.allclose(rgb[0, :, 2, 5], ref["rgb"][0, 2 * 8 + 5])  # row 2, column 5
    assert rgb_n.shape == (1, 2, 3, 6, 8) and torch.allclose(rgb_n[:, 1], rgb) and torch.allclose(depth_n[:, 0], depth)
    # centre ray: unit camera z = ego +x, so t is metres along x
    o_c, d_c = camera_rays(K, T, torch.tensor([[[3.5, 2.5]]]))
    assert d_c[0, 0].tolist() == pytest.approx([1.0, 0.0, 0.0])


def test_pixel_and_patch_selection():
    g = torch.Generator().manual_seed(0)
    uv = sample_random_pixels(5, 7, 35, generator=g)
    assert sorted((uv[:, 1] * 7 + uv[:, 0]).long().tolist()) == list(range(35))  # all distinct, integer centres
    p = sample_patches(20, 30, 4, 3, stride=2, generator=g)
    assert p.shape == (3, 4, 4, 2)
    assert bool((p[:, :, 1:, 0] - p[:, :, :-1, 0] == 2).all()) and bool((p[:, 1:, :, 1] - p[:, :-1, :, 1] == 2).all())
    assert p[..., 0].max() <= 29 and p[..., 1].max() <= 19 and p.min() >= 0
    images = torch.arange(2 * 3 * 4 * 5, dtype=torch.float32).reshape(2, 3, 4, 5)
    vals = gather_pixels(images, torch.tensor([[[4.0, 3.0]], [[0.0, 1.0]]]))
    assert vals[0, 0].tolist() == images[0, :, 3, 4].tolist() and vals[1, 0].tolist() == images[1, :, 1, 0].tolist()


def test_initial_density_is_moderate_and_colour_grey():
    grid = GridSpec.scaled(32, 32, 16)
    sx, sy, sz = grid.shape
    torch.manual_seed(0)
    D = 32
    planes = Triplane(*(torch.randn(1, D, a, b) * 0.3 + 1 for a, b in ((sx, sy), (sx, sz), (sy, sz))))
    r = Renderer(RenderConfig(n_samples=32), grid, D).eval()
    pts = torch.rand(1, 2000, 3) * 20 - 10
    rgb, sigma = r.query(planes, pts)
    assert 0.01 < sigma.median().item() < 0.2  # init_density 0.05 / m
    assert 0.3 < rgb.mean().item() < 0.7
