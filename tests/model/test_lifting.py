"""Camera-aware lifting (SPEC §3): projection and visibility, deformable sampling against naive loops,
per-item calibrations, camera-count / resolution independence, chunking, plane bookkeeping."""

import math

import numpy as np
import pytest
import torch

from tritool.geometry.camera import R_WAYMOCAM_CVCAM, make_K
from tritool.geometry.grid import GridSpec, axis_grid_to_ego, cell_centers_ego
from tritool.geometry.se3 import make_T
from tritool.model.lifting import (
    ChunkGeometry,
    CrossImageAttention,
    PerImageDeformableAttention,
    TriplaneLifting,
    chunk_geometry,
    deformable_sample,
    pillar_queries,
    project_reference_points,
    segment_softmax,
    sinusoidal_encoding,
)
from tritool.model.presets import LiftingConfig
from tritool.model.triplane import sample_triplane

GRID = GridSpec.scaled(8, 6, 4, extent_xy=30.0, inner_frac=0.5, inner_extent_xy=10.0, z_lo=-2.0, z_mid=4.0, z_hi=10.0)
H, W = 32, 48


def _T(yaw: float, t=(1.0, 0.0, 1.5)) -> np.ndarray:
    """Camera looking along ego heading `yaw` (rad, about +z), OpenCV axes, at ego position t."""
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return make_T(Rz @ R_WAYMOCAM_CVCAM, t)


def _rig(n: int, f: float = 20.0, yaw0: float = 0.0, h: int = H, w: int = W):
    """K (1, n, 3, 3), T (1, n, 4, 4): n cameras evenly around the ego (wide field of view)."""
    K = np.stack([make_K(f, f, (w - 1) / 2, (h - 1) / 2)] * n)
    T = np.stack([_T(yaw0 + 2 * math.pi * i / n) for i in range(n)])
    return torch.tensor(K, dtype=torch.float32)[None], torch.tensor(T, dtype=torch.float32)[None]


def _cfg(**kw) -> LiftingConfig:
    base = dict(variant="pillar", dim=16, heads=2, pillar_points=3, pillar_offsets=2, grid_offsets=3, sets=2, ffn_dim=24, pe_freqs=3,
                query_chunk=100000)
    base.update(kw)
    return LiftingConfig(**base)


def _lifting(seed=0, **kw) -> TriplaneLifting:
    torch.manual_seed(seed)
    m = TriplaneLifting(_cfg(**kw), GRID, in_channels=5, feat_dim=12).eval()
    # Move off the symmetric initialisation (zero attention logits / zero cross-image query) so the
    # tests exercise the learned paths, not just their starting values.
    with torch.no_grad():
        for layer in m.sets:
            layer.per_image.attention_weights.weight.normal_(0, 0.5)
            layer.per_image.sampling_offsets.weight.normal_(0, 0.5)
            layer.cross_image.q_proj.weight.normal_(0, 0.5)
    return m


# ------------------------------------------------------------------------------------------ projection


def test_projection_of_known_points_hand_computed():
    K = torch.tensor(make_K(100.0, 100.0, 47.5, 31.5), dtype=torch.float32)
    # Camera 0 looks forward from (1, 0, 1.5); camera 1 looks backward from the same place.
    T = torch.tensor(np.stack([_T(0.0), _T(math.pi)]), dtype=torch.float32)
    ref = torch.tensor([[[11.0, 2.0, 2.5]], [[-9.0, 3.0, 0.5]], [[11.0, -10.0, 1.5]]])  # (Q=3, Z=1, 3)
    n_uv, visible = project_reference_points(K.expand(1, 2, 3, 3), T[None], ref, (64, 96))
    # Point 0 relative (10, 2, 1) -> camera 0 (x right=-2, y down=-1, z=10): u = 100*-0.2+47.5 = 27.5,
    # v = 100*-0.1+31.5 = 21.5; grid_sample coords ((u+0.5)/96*2-1, (v+0.5)/64*2-1).
    torch.testing.assert_close(n_uv[0, 0, 0, 0], torch.tensor([28.0 / 48 - 1, 22.0 / 32 - 1]))
    # Point 1 relative (-10, 3, -1) -> camera 1 (x right=+y_ego=3, y down=1, z=10): u=77.5, v=41.5.
    torch.testing.assert_close(n_uv[0, 1, 1, 0], torch.tensor([78.0 / 48 - 1, 42.0 / 32 - 1]))
    # Behind camera 0 / behind camera 1 / outside the image (u = 147.5 > 95.5) are masked.
    assert visible[0, :, :, 0].tolist() == [[True, False, False], [False, True, False]]


def test_visibility_is_per_batch_item():
    K0, T0 = _rig(2, yaw0=0.0)
    K1, T1 = _rig(2, f=35.0, yaw0=math.pi / 2)  # rotated rig, narrower lenses
    K, T = torch.cat([K0, K1]), torch.cat([T0, T1])
    ref = pillar_queries(GRID, 3)["ref_ego"]
    geo = chunk_geometry(K, T, ref, (H, W))
    for b, (Kb, Tb) in enumerate([(K0, T0), (K1, T1)]):
        n_uv_b, vis_b = project_reference_points(Kb, Tb, ref, (H, W))
        assert torch.equal(geo.visible[b], vis_b[0])
        torch.testing.assert_close(geo.n_uv[b], n_uv_b[0])
    assert not torch.equal(geo.visible[0], geo.visible[1])  # the items really differ
    # Pairs are (b, n, q) rows of queries with at least one visible reference point, in order.
    seen = geo.visible.any(-1)
    assert geo.pairs.shape[0] == int(seen.sum())
    assert bool(seen[geo.pairs[:, 0], geo.pairs[:, 1], geo.pairs[:, 2]].all())
    # Anchors are exactly the visible (pair, reference point) entries, counted per (b, n).
    b, n, q = geo.pairs[geo.anchors[:, 0]].unbind(-1)
    assert int(geo.visible.sum()) == geo.anchors.shape[0] == sum(geo.anchor_group_sizes)
    assert bool(geo.visible[b, n, q, geo.anchors[:, 1]].all())
    assert geo.anchor_group_sizes == geo.visible.flatten(0, 1).flatten(1).sum(-1).tolist()


# ------------------------------------------------------------------------------------------ pure pieces


def _bilinear(img: np.ndarray, x: float, y: float) -> float:
    """Naive grid_sample(align_corners=False, zeros) of img (Hf, Wf) at normalised (x, y)."""
    Hf, Wf = img.shape
    px, py = ((x + 1) * Wf - 1) / 2, ((y + 1) * Hf - 1) / 2
    x0, y0 = math.floor(px), math.floor(py)
    total = 0.0
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1 - abs(px - xi)) * (1 - abs(py - yi))
            if 0 <= xi < Wf and 0 <= yi < Hf:
                total += wgt * img[yi, xi]
    return total


def test_deformable_sample_equals_naive_loop():
    g = torch.Generator().manual_seed(0)
    h, dh, Hf, Wf, M, S = 2, 3, 5, 7, 4, 3
    value = torch.randn(h, dh, Hf, Wf, generator=g, dtype=torch.float64)
    loc = torch.rand(M, h, S, 2, generator=g, dtype=torch.float64) * 2.4 - 1.2  # some samples off the image
    weights = torch.rand(M, h, S, generator=g, dtype=torch.float64)
    out = deformable_sample(value, loc, weights)
    expected = np.zeros((M, h * dh))
    for m in range(M):
        for head in range(h):
            for c in range(dh):
                expected[m, head * dh + c] = sum(
                    weights[m, head, s].item() * _bilinear(value[head, c].numpy(), *loc[m, head, s].tolist())
                    for s in range(S)
                )
    np.testing.assert_allclose(out.numpy(), expected, atol=1e-12)
    # Exact value at a pixel centre: pixel (col 2, row 1) of head 1 channel 0.
    at = torch.tensor([[[[(2 + 0.5) / Wf * 2 - 1, (1 + 0.5) / Hf * 2 - 1]]] * h], dtype=torch.float64)
    one = deformable_sample(value, at, torch.ones(1, h, 1, dtype=torch.float64))
    assert one[0, dh].item() == value[1, 0, 1, 2].item()


def test_per_image_attention_equals_naive_loop():
    torch.manual_seed(1)
    B, N, C, D, h, Z, P = 2, 3, 4, 8, 2, 3, 2
    layer = PerImageDeformableAttention(C, D, h, Z, P, offset_scale=0.1).double()
    with torch.no_grad():
        layer.sampling_offsets.weight.normal_(0, 0.3)
        layer.attention_weights.weight.normal_(0, 0.5)
    feats = torch.randn(B, N, C, 6, 9, dtype=torch.float64)
    K = torch.cat([_rig(N)[0], _rig(N, f=30.0, yaw0=0.4)[0]]).double()
    T = torch.cat([_rig(N)[1], _rig(N, f=30.0, yaw0=0.4)[1]]).double()
    ref = pillar_queries(GRID, Z)["ref_ego"][::7].double()  # a few queries with 3 reference points each
    geo = chunk_geometry(K, T, ref, (H, W))
    query = torch.randn(B, ref.shape[0], D, dtype=torch.float64)
    values = layer.values(feats)
    out = layer(query, values, geo)

    with torch.no_grad():
        for row, (b, n, q) in enumerate(geo.pairs.tolist()):
            off = layer.sampling_offsets(query[b, q]).view(h, Z, P, 2) * 0.1
            logit = layer.attention_weights(query[b, q]).view(h, Z, P)
            vis = geo.visible[b, n, q]  # (Z,)
            for head in range(h):
                terms = []
                for z in range(Z):
                    for p in range(P):
                        if not vis[z]:
                            continue
                        x, y = (geo.n_uv[b, n, q, z] + off[head, z, p]).tolist()
                        terms.append((logit[head, z, p].item(), [
                            _bilinear(values[b, n, head, c].numpy(), x, y) for c in range(D // h)]))
                mx = max(t[0] for t in terms)
                wsum = sum(math.exp(t[0] - mx) for t in terms)
                expected = sum(math.exp(t[0] - mx) / wsum * np.array(t[1]) for t in terms)
                np.testing.assert_allclose(out[row, head * (D // h):(head + 1) * (D // h)].numpy(), expected,
                                           atol=1e-10)


def test_segment_softmax_and_sinusoidal_encoding_exact():
    logits = torch.tensor([[0.0], [math.log(3.0)], [5.0]])
    a = segment_softmax(logits, torch.tensor([1, 1, 0]), 3)
    torch.testing.assert_close(a[:, 0], torch.tensor([0.25, 0.75, 1.0]))
    enc = sinusoidal_encoding(torch.tensor([[0.5, -0.25, 0.3]]), torch.tensor([[1.0, 1.0, 0.0]]), 2)
    # Per axis: sin(pi n), sin(2 pi n), cos(pi n), cos(2 pi n); the masked z axis is zeros.
    s2 = math.sqrt(0.5)
    expected = [1.0, 0.0, 0.0, -1.0, -s2, -1.0, s2, 0.0, 0.0, 0.0, 0.0, 0.0]
    torch.testing.assert_close(enc[0], torch.tensor(expected), atol=1e-6, rtol=0)


def test_cross_image_attention_starts_as_visibility_weighted_mean():
    torch.manual_seed(2)
    layer = CrossImageAttention(dim=4, heads=2)
    query = torch.randn(1, 3, 4)
    # Query 0 seen by cameras 0 and 2 (1 of 4 and 3 of 4 reference points), query 2 by camera 1 only,
    # query 1 by none.
    pairs = torch.tensor([[0, 0, 0], [0, 1, 2], [0, 2, 0]])
    pair_vis = torch.tensor([0.25, 0.5, 0.75])
    v = torch.tensor([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0], [-3.0, 2.0, 1.0, 0.0]])
    geo = ChunkGeometry(None, None, pairs, pair_vis, None, [])
    out = layer(query, v, geo)
    fused = torch.stack([0.25 * v[0] + 0.75 * v[2], torch.zeros(4), v[1]])  # weights vis / sum(vis)
    torch.testing.assert_close(out[0], layer.out_proj(fused))


def test_pillar_reference_points_hand_computed():
    q = pillar_queries(GRID, 2)
    Sx, Sy, Sz = GRID.shape
    assert q["ref_ego"].shape == (Sx * Sy + Sx * Sz + Sy * Sz, 2, 3)
    centres = cell_centers_ego(GRID)
    # P_xy query (ix=5, iy=1): x, y at that cell centre; z anchors at grid z = 1, 3 (of 4 cells).
    ref = q["ref_ego"][5 * Sy + 1].double()
    zs = axis_grid_to_ego(np.array([1.0, 3.0]), GRID.z)
    np.testing.assert_allclose(ref[:, 0].numpy(), centres[5, 1, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(ref[:, 1].numpy(), centres[5, 1, 0, 1], rtol=1e-6)
    np.testing.assert_allclose(ref[:, 2].numpy(), zs, rtol=1e-6)
    assert zs.tolist() == [0.0, 4.0]  # z: 3 inner cells of 2 m from -2 m, so g=1 -> 0 m, g=3 -> 4 m (the edge)
    # P_yz query (iy=2, iz=3): anchors along x at grid x = 2, 6 (of 8); x knots g 0/2/6/8 are
    # -30/-10/+10/+30 m (2 inner cells of 5 m each side), so exactly the inner/outer edges.
    ref = q["ref_ego"][Sx * Sy + Sx * Sz + 2 * Sz + 3]
    np.testing.assert_allclose(ref[:, 0].numpy(), [-10.0, 10.0], atol=1e-5)


# ------------------------------------------------------------------------------------------ the module


@pytest.mark.parametrize("variant", ["pillar", "grid"])
def test_batch_with_different_calibrations_matches_one_by_one(variant):
    lift = _lifting(variant=variant)
    torch.manual_seed(3)
    feats = torch.randn(2, 3, 5, 8, 12)
    K0, T0 = _rig(3)
    K1, T1 = _rig(3, f=30.0, yaw0=1.0)
    batch = lift(feats, torch.cat([K0, K1]), torch.cat([T0, T1]), (H, W))
    one = lift(feats[:1], K0, T0, (H, W))
    two = lift(feats[1:], K1, T1, (H, W))
    for pb, p0, p1 in zip(batch, one, two):
        torch.testing.assert_close(pb[:1], p0, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(pb[1:], p1, atol=1e-5, rtol=1e-5)
    # Same features, different calibration -> a different triplane (item 1 is not computed from item 0's cameras).
    same = lift(feats[1:], K0, T0, (H, W))
    assert (same.xy - two.xy).abs().max() > 1e-3


@pytest.mark.parametrize("variant", ["pillar", "grid"])
def test_chunked_equals_unchunked(variant):
    lift = _lifting(variant=variant)
    torch.manual_seed(4)
    feats = torch.randn(2, 3, 5, 8, 12)
    K, T = _rig(3)
    K, T = K.expand(2, -1, -1, -1), T.expand(2, -1, -1, -1)
    full = lift(feats, K, T, (H, W))
    lift.cfg.query_chunk = 7  # not a divisor of any plane size: chunks straddle planes
    chunked = lift(feats, K, T, (H, W))
    for a, b in zip(full, chunked):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("variant", ["pillar", "grid"])
def test_continuing_from_cached_query_states_equals_one_pass(variant):
    """forward(start=(k, query_states(k))) runs only sets k.. and gives forward()'s planes (what a policy that
    fine-tunes the last set starts from); chunk sizes need not match."""
    lift = _lifting(variant=variant, sets=3)
    torch.manual_seed(5)
    feats = torch.randn(2, 3, 5, 8, 12)
    K, T = _rig(3)
    K, T = K.expand(2, -1, -1, -1), T.expand(2, -1, -1, -1)
    full = lift(feats, K, T, (H, W))
    for k in (0, 1, 2):
        lift.cfg.query_chunk = 100000
        states = lift.query_states(feats, K, T, (H, W), k)
        assert states.shape == (2, lift.num_queries, 16)
        lift.cfg.query_chunk = 11
        for a, b in zip(full, lift(feats, K, T, (H, W), start=(k, states))):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    # the states really are the input of set k: perturbing them changes the planes
    bumped = lift(feats, K, T, (H, W), start=(2, lift.query_states(feats, K, T, (H, W), 2) + 0.5))
    assert (bumped.xy - full.xy).abs().max() > 1e-3


def test_same_weights_any_camera_count_and_resolution():
    lift = _lifting()
    shapes = set()
    for n, (h, w), (hf, wf) in [(4, (32, 48), (8, 12)), (7, (48, 80), (12, 20))]:
        K, T = _rig(n, h=h, w=w)
        planes = lift(torch.randn(1, n, 5, hf, wf), K, T, (h, w))
        assert all(bool(torch.isfinite(p).all()) for p in planes)
        shapes.add(tuple(tuple(p.shape) for p in planes))
    assert shapes == {((1, 12, 8, 6), (1, 12, 8, 4), (1, 12, 6, 4))}


def test_invisible_camera_changes_nothing_and_camera_order_does_not_matter():
    lift = _lifting()
    torch.manual_seed(5)
    feats = torch.randn(1, 3, 5, 8, 12)
    K, T = _rig(3)
    K = K * torch.tensor([1.0, 1.2, 0.9])[None, :, None, None]  # three different lenses
    K[..., 2, 2] = 1.0
    base = lift(feats, K, T, (H, W))
    # A fourth camera far above the box, looking up: it sees no reference point.
    T_up = torch.tensor(make_T(np.eye(3), [0.0, 0.0, 500.0]), dtype=torch.float32)  # camera z = ego +z
    with_up = lift(torch.cat([feats, torch.randn(1, 1, 5, 8, 12)], 1), torch.cat([K, K[:, :1]], 1),
                   torch.cat([T, T_up[None, None]], 1), (H, W))
    # No camera index enters the model: permuting the cameras (images with their calibrations) is a no-op.
    perm = [2, 0, 1]
    permuted = lift(feats[:, perm], K[:, perm], T[:, perm], (H, W))
    for a, b, c in zip(base, with_up, permuted):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(a, c, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("variant", ["grid", "pillar"])
def test_plane_bookkeeping_means_along_the_collapsed_axis(variant, monkeypatch):
    """Replace the attention stack by a known per-query value and check which plane cell it lands in."""
    lift = _lifting(variant=variant)
    lift.out_proj = torch.nn.Linear(16, 1, bias=False)
    with torch.no_grad():
        lift.out_proj.weight.zero_()
        lift.out_proj.weight[0, 0] = 1.0
    lift.out_norm = torch.nn.ModuleList(torch.nn.Identity() for _ in range(3))
    lift.feat_dim = 1
    Sx, Sy, Sz = GRID.shape
    if variant == "grid":
        ix, iy, iz = torch.meshgrid(torch.arange(Sx), torch.arange(Sy), torch.arange(Sz), indexing="ij")
        code = (100 * ix + 10 * iy + iz).reshape(-1).float()
    else:
        code = torch.cat([torch.arange(Sx * Sy), 1000 + torch.arange(Sx * Sz), 2000 + torch.arange(Sy * Sz)]).float()

    def fake_chunk(s, e, values, K, T_ego_cam, image_hw, sets=slice(None), q0=None):
        out = torch.zeros(K.shape[0], e - s, 16)
        out[..., 0] = code[s:e]
        return out

    monkeypatch.setattr(lift, "_run_chunk", fake_chunk)
    lift.cfg.query_chunk = 5
    K, T = _rig(2)
    planes = lift(torch.randn(1, 2, 5, 8, 12), K, T, (H, W))
    if variant == "grid":
        ar = torch.arange
        exp_xy = 100 * ar(Sx)[:, None] + 10 * ar(Sy)[None] + (Sz - 1) / 2
        exp_xz = 100 * ar(Sx)[:, None] + 10 * (Sy - 1) / 2 + ar(Sz)[None]
        exp_yz = 100 * (Sx - 1) / 2 + 10 * ar(Sy)[:, None] + ar(Sz)[None]
    else:
        exp_xy = torch.arange(Sx * Sy).view(Sx, Sy)
        exp_xz = 1000 + torch.arange(Sx * Sz).view(Sx, Sz)
        exp_yz = 2000 + torch.arange(Sy * Sz).view(Sy, Sz)
    for got, exp in zip(planes, (exp_xy, exp_xz, exp_yz)):
        torch.testing.assert_close(got[0, 0], exp.float())


def test_initial_triplane_product_is_not_near_zero_and_gradients_flow():
    torch.manual_seed(6)
    lift = TriplaneLifting(_cfg(), GRID, in_channels=5, feat_dim=12)
    K, T = _rig(4)
    feats = torch.randn(1, 4, 5, 8, 12, requires_grad=True)
    planes = lift(feats, K, T, (H, W))
    for p in planes:  # LayerNorm bias 1, gain 0.5: per-cell mean exactly 1, std 0.5
        torch.testing.assert_close(p.mean(1), torch.ones_like(p.mean(1)), atol=1e-5, rtol=0)
    f = sample_triplane(planes, torch.rand(1, 256, 3) * 1.8 - 0.9)
    assert f.mean().item() > 0.5
    f.sum().backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0
    for layer in lift.sets:
        assert layer.per_image.sampling_offsets.weight.grad.abs().sum() > 0
        assert layer.per_image.attention_weights.weight.grad.abs().sum() > 0
        assert layer.cross_image.k_proj.weight.grad is not None


def test_checkpointed_chunks_give_the_same_values_and_gradients():
    torch.manual_seed(7)
    feats = torch.randn(1, 3, 5, 8, 12)
    K, T = _rig(3)
    grads = []
    for ckpt in (False, True):
        lift = _lifting(query_chunk=20, checkpoint=ckpt).train()
        f = feats.clone().requires_grad_(True)
        planes = lift(f, K, T, (H, W))
        (planes.xy.square().sum() + planes.xz.sum() + planes.yz.sum()).backward()
        grads.append((planes, f.grad, lift.sets[1].per_image.sampling_offsets.weight.grad))
    for a, b in zip(grads[0][0], grads[1][0]):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(grads[0][1], grads[1][1])
    torch.testing.assert_close(grads[0][2], grads[1][2])


def test_learned_queries_start_at_zero_and_each_row_moves_only_its_own_plane_cell():
    """lifting.learned_queries: a zero embedding per query, so a fresh model equals one without it; a pillar
    query writes only its own plane cell (queries never attend to each other), so changing the row of the
    P_xz query (ix, iz) = (2, 1) changes that cell of P_xz and nothing else of the triplane."""
    feats = torch.randn(1, 3, 5, 8, 12, generator=torch.Generator().manual_seed(5))
    K, T = _rig(3)
    plain = _lifting(seed=3)
    learned = _lifting(seed=3, learned_queries=True)
    assert learned.query_embed.shape == (learned.num_queries, 16) and not learned.query_embed.any()
    missing = learned.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing == ["query_embed"]
    before = learned(feats, K, T, (H, W))
    for a, b in zip(plain(feats, K, T, (H, W)), before):
        assert torch.equal(a, b)
    Sx, Sy, Sz = GRID.shape
    row = Sx * Sy + 2 * Sz + 1  # P_xy queries first, then P_xz in (ix, iz) order
    with torch.no_grad():
        learned.query_embed[row] = torch.randn(16, generator=torch.Generator().manual_seed(6))
    after = learned(feats, K, T, (H, W))
    assert torch.equal(after.xy, before.xy) and torch.equal(after.yz, before.yz)
    changed = (after.xz != before.xz).any(1)[0]  # (Sx, Sz)
    assert changed.nonzero().tolist() == [[2, 1]]
    # a random weighting: a plain sum of LayerNorm outputs has no gradient
    (after.xz * torch.randn(after.xz.shape, generator=torch.Generator().manual_seed(7))).sum().backward()
    grad_rows = learned.query_embed.grad.abs().sum(1).nonzero().flatten()
    assert set(grad_rows.tolist()) == set(range(Sx * Sy, Sx * Sy + Sx * Sz))  # every P_xz query, nothing else
