"""FSQ: every code round-trips, indices are mixed-radix (dimension 0 least significant), STE gradients."""

import math

import pytest
import torch

from tritool.model.fsq import FSQ

LEVEL_SETS = [[8, 5, 5, 5], [8, 6, 5]]


@pytest.mark.parametrize("levels", LEVEL_SETS)
def test_every_code_round_trips(levels):
    fsq = FSQ(levels, dim=16)
    n = math.prod(levels)
    assert fsq.codebook_size == n
    idx = torch.arange(n)
    codes = fsq.indices_to_codes(idx)
    assert codes.shape == (n, len(levels))
    assert torch.equal(fsq.codes_to_indices(codes), idx)  # decode(encode) exact over every code
    assert len({tuple(c) for c in codes.tolist()}) == n  # all distinct
    # each dim takes exactly L values, (k - L // 2) / (L // 2), k = 0..L-1 (even L: one more below zero)
    for i, L in enumerate(levels):
        half = L // 2
        expected = torch.tensor([(k - half) / half for k in range(L)], dtype=codes.dtype)
        assert torch.equal(codes[:, i].unique(), expected)
    # every code is reachable through bound + round: invert the tanh bound at each code's integer value, moved
    # 0.1 towards the range centre (-offset) since the extreme integers are limits the open range never attains
    q = codes * fsq._half_width
    y = q - 0.1 * torch.sign(q + fsq._offset)
    pre = torch.atanh((y + fsq._offset) / fsq._half_l) - fsq._shift
    assert torch.isfinite(pre).all()
    assert torch.equal(fsq.quantize(pre), codes)
    assert torch.equal(fsq.codes_to_indices(fsq.quantize(pre)), idx)


def test_mixed_radix_basis_order():
    fsq = FSQ([8, 6, 5], dim=4)
    assert fsq.basis == [1, 8, 48]
    # digits (3, 2, 4): index = 3 + 2*8 + 4*48
    codes = torch.tensor([[(3 - 4) / 4, (2 - 3) / 3, (4 - 2) / 2]])
    assert fsq.codes_to_indices(codes).tolist() == [3 + 2 * 8 + 4 * 48]
    d = fsq.describe()
    assert d["levels"] == [8, 6, 5] and d["basis"] == [1, 8, 48] and d["codebook_size"] == 240
    assert d["project_in"]["weight"] == [3, 4] and d["project_out"]["weight"] == [4, 3]
    assert "least significant" in d["basis_order"]


@pytest.mark.parametrize("levels", LEVEL_SETS)
def test_forward_shapes_and_index_range(levels):
    torch.manual_seed(0)
    fsq = FSQ(levels, dim=12)
    z = torch.randn(3, 7, 12) * 5
    z_q, idx = fsq(z)
    assert z_q.shape == z.shape and idx.shape == (3, 7) and idx.dtype == torch.int64
    assert int(idx.min()) >= 0 and int(idx.max()) < math.prod(levels)
    assert torch.allclose(fsq.decode_indices(idx), z_q, atol=1e-6)  # tokens decode to the same features


def test_bound_keeps_zero_at_zero_and_range():
    fsq = FSQ([8, 5], dim=2)
    assert torch.allclose(fsq.bound(torch.zeros(2)), torch.zeros(2), atol=1e-6)
    big = fsq.quantize(torch.tensor([[50.0, 50.0], [-50.0, -50.0]]))
    assert big.tolist() == [[0.75, 1.0], [-1.0, -1.0]]  # 8 levels: -4..3 over 4; 5 levels: -2..2 over 2


def test_gradients_pass_straight_through_rounding():
    fsq = FSQ([8, 5, 5, 5], dim=6)
    z = torch.tensor([[0.3, -1.2, 0.05, 2.0]], requires_grad=True)
    fsq.quantize(z).sum().backward()
    # round is identity for the gradient, so d codes / dz = bound'(z) / (L // 2)
    expected = (1 - torch.tanh(z.detach() + fsq._shift) ** 2) * fsq._half_l / fsq._half_width
    assert torch.allclose(z.grad, expected, rtol=1e-6)
    # and through the whole layer to both projections
    x = torch.randn(5, 6, requires_grad=True)
    z_q, _ = fsq(x)
    z_q.pow(2).sum().backward()
    assert x.grad.abs().sum() > 0 and fsq.project_in.weight.grad.abs().sum() > 0


def _rig_batch(n_cams: int = 4, hw=(64, 96)):
    """Random images and a ring of n_cams cameras (OpenCV axes) around the ego, for the cpu-small preset."""
    import numpy as np

    from tritool.geometry.camera import R_WAYMOCAM_CVCAM, make_K
    from tritool.geometry.se3 import make_T

    H, W = hw
    Ts = []
    for i in range(n_cams):
        a = 2 * math.pi * i / n_cams
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        Ts.append(make_T(Rz @ R_WAYMOCAM_CVCAM, [1.0, 0.0, 1.5]))
    K = torch.tensor(np.stack([make_K(40.0, 40.0, (W - 1) / 2, (H - 1) / 2)] * n_cams), dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    return torch.rand(1, n_cams, 3, H, W, generator=g), K[None], torch.tensor(np.stack(Ts), dtype=torch.float32)[None]


def test_quantised_planes_start_where_the_continuous_ones_do():
    """cpu-small with --fsq-levels 8,5,5,5 against the continuous model with the same encoder and lifting
    weights: the renderer's input, the product f_xy f_xz f_yz at points in the box, starts at the same
    magnitude (continuous ~1: the lifting's LayerNorm bias 1); before the fix FSQ's zero-mean project_out
    made it ~0.05, starving the decoder and all three planes of gradient."""
    from tritool.model.autoencoder import TriplaneAutoencoder
    from tritool.model.presets import get_preset
    from tritool.model.triplane import sample_triplane

    images, K, T = _rig_batch()
    torch.manual_seed(0)
    cont = TriplaneAutoencoder(get_preset("cpu-small"), with_renderer=False)
    torch.manual_seed(0)
    disc = TriplaneAutoencoder(get_preset("cpu-small", ["fsq_levels=[8,5,5,5]"]), with_renderer=False)
    n = torch.rand(1, 4096, 3, generator=torch.Generator().manual_seed(1)) * 1.8 - 0.9
    with torch.no_grad():
        planes_c = cont.encode(images, K, T)
        torch.testing.assert_close(disc.encode_continuous(images, K, T).xy, planes_c.xy)  # same weights
        planes_q = disc.encode(images, K, T)
        prod_c = sample_triplane(planes_c, n).abs().mean().item()
        prod_q = sample_triplane(planes_q, n).abs().mean().item()
    assert prod_c > 0.8
    assert 0.7 < prod_q / prod_c < 1.4, (prod_q, prod_c)
    for pc, pq in zip(planes_c, planes_q):  # each plane's channel mean starts at the continuous one (~1)
        assert abs(pq.mean().item() - pc.mean().item()) < 0.15


def test_project_out_bias_is_the_plane_mean_and_tokens_still_decode():
    fsq = FSQ([8, 5, 5, 5], dim=6, out_bias=1.0)
    assert torch.equal(fsq.project_out.bias, torch.ones(6))
    z = torch.randn(5, 6)
    z_q, idx = fsq(z)
    torch.testing.assert_close(fsq.decode_indices(idx), z_q)  # a token alone gives the plane feature
    zero = fsq.indices_to_codes(torch.tensor([fsq.codes_to_indices(torch.zeros(1, 4)).item()]))
    torch.testing.assert_close(fsq.project_out(zero), torch.ones(1, 6))  # code 0 decodes to the mean


def test_codes_under_bf16_autocast_equal_float32_codes():
    """Training under autocast quantises exactly as export does in float32 (same indices for every cell)."""
    torch.manual_seed(0)
    fsq = FSQ([8, 5, 5, 5], dim=32, out_bias=1.0)
    z = torch.randn(20_000, 32) * 0.5 + 1.0  # LayerNorm-like plane features
    _, idx32 = fsq(z)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, idx16 = fsq(z)
    assert torch.equal(idx16, idx32)
