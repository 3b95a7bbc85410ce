"""Presets, exact JSON round trip, "a.b=value" overrides, parameter counts per part, and the assembly."""

import dataclasses
import json

import pytest
import torch

from tritool.errors import TritoolError
from tritool.geometry.camera import pixel_grid, pixel_rays
from tritool.geometry.grid import GridSpec
from tritool.model.lifting import TriplaneLifting
from tritool.model.presets import (
    PRESETS,
    LiftingConfig,
    ModelConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    get_preset,
)
from tritool.model.autoencoder import parameter_counts


def test_paper_preset_matches_the_paper():
    cfg = get_preset("paper")
    assert cfg.grid_spec() == GridSpec.paper()
    assert cfg.grid_spec().shape == (96, 96, 48) and cfg.feat_dim == 192
    assert cfg.image_hw == (320, 512)
    assert cfg.encoder.backbone == "dinov2_small" and cfg.encoder.out_channels == 192
    assert cfg.lifting.sets == 2  # per-image + cross-image per set: 4 attention layers
    assert cfg.encoder.weights is None and not cfg.encoder.allow_download  # offline by default


def test_cpu_small_preset():
    cfg = get_preset("cpu-small")
    spec = cfg.grid_spec()
    assert spec.shape == (32, 32, 16) and cfg.feat_dim == 32
    assert spec.extent_m == ((-60.0, 60.0), (-60.0, 60.0), (-3.0, 25.0))
    assert spec.x.m_knots == (-60.0, -24.0, 24.0, 60.0) and spec.x.g_knots == (0.0, 4.0, 28.0, 32.0)
    assert cfg.encoder.backbone == "small_cnn" and cfg.lifting.variant == "pillar"
    assert cfg.image_hw[0] % cfg.encoder.stride == 0 and cfg.image_hw[1] % cfg.encoder.stride == 0


def test_cpu_real_preset():
    """cpu-small's encoder, lifting and box with twice the cells per axis, D_f 16, importance sampling and
    learned lifting queries."""
    from tritool.engine.config import get_fit_preset

    real, small = get_preset("cpu-real"), get_preset("cpu-small")
    spec = real.grid_spec()
    assert spec.shape == (64, 64, 32) and real.feat_dim == 16
    assert spec.extent_m == small.grid_spec().extent_m
    assert spec.x.m_knots == (-60.0, -24.0, 24.0, 60.0) and spec.x.g_knots == (0.0, 8.0, 56.0, 64.0)
    assert spec.z.m_knots == (-3.0, 9.0, 25.0) and spec.z.g_knots == (0.0, 24.0, 32.0)
    # 16 x (64*64 + 64*32 + 64*32) floats per frame, twice cpu-small's 32 x (32*32 + 2 * 32*16) = 65,536.
    assert real.feat_dim * (64 * 64 + 2 * 64 * 32) == 131_072
    assert real.render.n_samples == 16 and real.render.n_importance == 16 and small.render.n_importance == 0
    assert real.encoder == small.encoder and real.image_hw == small.image_hw
    assert real.lifting.learned_queries and not small.lifting.learned_queries
    assert dataclasses.replace(real.lifting, learned_queries=False) == small.lifting
    fit = get_fit_preset("cpu-real")
    assert fit.preset == "cpu-real" and fit.model == real and fit.train.lpips_patches == 0


def test_unknown_preset():
    with pytest.raises(TritoolError, match="cpu-small"):
        get_preset("huge")


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_json_round_trip_is_exact(name):
    cfg = get_preset(name, ["fsq_levels=[8,5,5,5]", "encoder.weights=/w/dino.pth"])
    text = json.dumps(config_to_dict(cfg), sort_keys=True)
    back = config_from_dict(json.loads(text))
    assert back == cfg
    assert isinstance(back.image_hw, tuple) and back.fsq_levels == [8, 5, 5, 5]
    assert json.dumps(config_to_dict(back), sort_keys=True) == text


def test_from_dict_rejects_unknown_keys_and_fills_defaults():
    d = config_to_dict(get_preset("cpu-small"))
    d["lifting"]["heads_typo"] = 3
    with pytest.raises(TritoolError, match="heads_typo"):
        config_from_dict(d)
    assert config_from_dict({"name": "x"}) == ModelConfig(name="x")


def test_overrides_parse_types():
    cfg = get_preset("cpu-small", [
        "lifting.variant=grid", "lifting.offset_scale=0.1", "lifting.heads=2", "image_hw=[80,128]",
        "render.n_samples=16", "encoder.weights=cache", "lifting.checkpoint=true", "fsq_levels=[7,5,5]",
    ])
    assert cfg.lifting.variant == "grid" and cfg.lifting.offset_scale == 0.1 and cfg.lifting.heads == 2
    assert cfg.image_hw == (80, 128) and cfg.render.n_samples == 16 and cfg.encoder.weights == "cache"
    assert cfg.lifting.checkpoint is True and cfg.fsq_levels == [7, 5, 5]
    assert get_preset("cpu-small", ["encoder.weights=none", "fsq_levels=null"]).encoder.weights is None
    # Overrides return a copy; the preset itself is untouched.
    assert get_preset("cpu-small").lifting.variant == "pillar"
    assert apply_overrides(cfg, ["lifting.dim=64"]).lifting.dim == 64 and cfg.lifting.dim == 32


@pytest.mark.parametrize("bad", ["lifting.heads=abc", "lifting.nope=1", "nosection.x=1", "lifting.heads", "image_hw=[1]"])
def test_bad_overrides_raise(bad):
    with pytest.raises(TritoolError):
        get_preset("cpu-small", [bad])


# Parameter counts, derived by hand from the layer shapes (Linear a->b: a*b + b, Conv k x k a->b: a*b*k*k + b,
# LayerNorm / GroupNorm c: 2c) and checked against the modules' own parameters: a layer added, dropped or
# resized in the code changes the module's count and fails these.
#
# Lifting (TriplaneLifting), per part, d = dim, hzp = heads * anchors * offsets:
#   pos MLP (6 pe_freqs -> d -> d), plane embedding 3 x d (pillar only), per set: value 1x1 conv (C -> d),
#   sampling offsets (d -> 2 hzp), attention weights (d -> hzp), cross-image q/k/out (3 x d -> d),
#   2 LayerNorms, FFN (d -> ffn -> d); output projection (d -> D_f, none when d = D_f), 3 output LayerNorms.
#
# cpu-small pillar: d 32, 4 heads x 4 points x 2 offsets (hzp 32), pe 6, FFN 64, C = D_f = 32:
#   pos 36*32+32 + 32*32+32 = 2,240; plane 96; per set 1,056 + (32*64+64 = 2,112) + (32*32+32 = 1,056)
#   + 3,168 + 128 + (32*64+64 + 64*32+32 = 4,192) = 11,712, x2 = 23,424; output LNs 192 -> 25,952.
# cpu-small grid: 4 heads x 1 anchor x 4 offsets (hzp 16): per set 1,056 + (32*32+32 = 1,056)
#   + (32*16+16 = 528) + 3,168 + 128 + 4,192 = 10,128, x2 = 20,256; no plane embedding -> 22,688.
# paper pillar: d 192, 8 heads x 8 points x 1 offset (hzp 64), pe 7, FFN 768, C = D_f = 192:
#   pos 42*192+192 + 192*192+192 = 45,312; plane 576; per set 37,056 + (192*128+128 = 24,704)
#   + (192*64+64 = 12,352) + 111,168 + 768 + (2*192*768+768+192 = 295,872) = 481,920, x2 = 963,840;
#   output LNs 1,152 -> 1,010,880. (The paper reports 6.5M for its 4 attention layers, widths unpublished.)
# paper grid: 8 heads x 1 x 4 (hzp 32): per set 37,056 + (192*64+64 = 12,352) + (192*32+32 = 6,176)
#   + 111,168 + 768 + 295,872 = 463,392, x2 = 926,784 -> 45,312 + 926,784 + 1,152 = 973,248.
# cpu-real: cpu-small's lifting with D_f 16 < d 32: + output projection 32*16+16 = 528; output LNs 3 x 2 x 16
#   = 96 instead of 192: pillar 25,952 - 96 + 528 = 26,384; grid 22,688 - 96 + 528 = 23,120; plus its learned
#   queries, d 32 per query: pillar 64*64 + 2 * 64*32 = 8,192 queries -> 26,384 + 262,144 = 288,528; the tiny
#   8x8x4 grid 256 queries -> 23,120 + 8,192 = 31,312.
LIFTING_COUNTS = {("cpu-small", "pillar"): 25_952, ("cpu-small", "grid"): 22_688,
                  ("cpu-real", "pillar"): 288_528, ("cpu-real", "grid"): 31_312,
                  ("paper", "pillar"): 1_010_880, ("paper", "grid"): 973_248}


@pytest.mark.parametrize("name,variant", sorted(LIFTING_COUNTS))
def test_lifting_parameter_count_by_hand(name, variant):
    over = [f"lifting.variant={variant}"]
    if variant == "grid":
        over += ["grid.sx=8", "grid.sy=8", "grid.sz=4"]  # the same weights; a tiny grid keeps the buffers small
    cfg = get_preset(name, over)
    m = TriplaneLifting(cfg.lifting, cfg.grid_spec(), cfg.encoder.out_channels, cfg.feat_dim)
    assert sum(p.numel() for p in m.parameters()) == LIFTING_COUNTS[(name, variant)]


def test_paper_lifting_parts_by_hand():
    """The paper lifting's parts, each against its hand count (see above), from the module's parameters."""
    cfg = get_preset("paper")
    m = TriplaneLifting(cfg.lifting, cfg.grid_spec(), 192, 192)

    def n(mod):
        return sum(p.numel() for p in mod.parameters())

    assert n(m.pos_mlp) == 45_312 and m.plane_embed.numel() == 576
    s = m.sets[0]
    assert n(s.per_image.value_proj) == 37_056
    assert tuple(s.per_image.sampling_offsets.weight.shape) == (128, 192) and n(s.per_image.sampling_offsets) == 24_704
    assert n(s.per_image.attention_weights) == 12_352 and n(s.cross_image) == 111_168
    assert n(s.norm1) + n(s.norm2) == 768 and n(s.ffn) == 295_872 and n(s) == 481_920
    assert len(m.sets) == 2 and n(m.out_proj) == 0 and n(m.out_norm) == 1_152


def test_model_parameter_counts_by_hand():
    """parameter_counts per part against hand counts.

    cpu-small encoder (SmallCNN width 32, stride 4, rgb_skip): conv 3->32 3x3 896, GN 64, conv 32->32 9,248,
    GN 64, conv 32->64 18,496, GN 128, conv 64->64 36,928, GN 128, proj (64+3)->32 1x1 2,176 = 68,128.
    Renderer (D_f 32): decoder 32*64+64 + 64*64+64 + 64*4+4 = 6,532; background (3 + 6*4 = 27 inputs)
    27*32+32 + 32*3+3 = 995 -> 7,527. FSQ 8,5,5,5 on 32: 32*4+4 + 4*32+32 = 292.
    paper encoder: ViT-S/14 22,056,192 (test_encoders.py) + proj 384->192 1x1 73,920 = 22,130,112;
    renderer (D_f 192): 192*64+64 + 4,160 + 260 + 995 = 17,767.
    """
    small = {"encoder": 68_128, "lifting": 25_952, "renderer": 7_527, "fsq": 0}
    assert parameter_counts(get_preset("cpu-small")) == {**small, "total": sum(small.values())}
    fsq = {**small, "fsq": 292}
    assert parameter_counts(get_preset("cpu-small", ["fsq_levels=[8,5,5,5]"])) == {**fsq, "total": sum(fsq.values())}
    paper = {"encoder": 22_130_112, "lifting": 1_010_880, "renderer": 17_767, "fsq": 0}
    assert parameter_counts(get_preset("paper")) == {**paper, "total": 23_158_759}


def _tiny_cfg(**over) -> ModelConfig:
    o = ["grid.sx=8", "grid.sy=8", "grid.sz=4", "feat_dim=8", "encoder.out_channels=8", "encoder.width=8",
         "lifting.dim=8", "lifting.heads=2", "lifting.ffn_dim=16", "lifting.pillar_points=2", "render.n_samples=8",
         "image_hw=[16,24]"]
    return get_preset("cpu-small", o + [f"{k}={v}" for k, v in over.items()])


def _batch(B=1, N=2, H=16, W=24):
    import math

    import numpy as np

    from tritool.geometry.camera import R_WAYMOCAM_CVCAM, make_K
    from tritool.geometry.se3 import make_T

    Ts = []
    for i in range(N):
        a = 2 * math.pi * i / N
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        Ts.append(make_T(Rz @ R_WAYMOCAM_CVCAM, [1.0, 0.0, 1.5]))
    K = torch.tensor(np.stack([make_K(12.0, 12.0, (W - 1) / 2, (H - 1) / 2)] * N), dtype=torch.float32)
    T = torch.tensor(np.stack(Ts), dtype=torch.float32)
    return torch.rand(B, N, 3, H, W), K.expand(B, N, 3, 3), T.expand(B, N, 4, 4)


def test_autoencoder_forward_backward_and_counts():
    from tritool.model.autoencoder import TriplaneAutoencoder

    torch.manual_seed(0)
    cfg = _tiny_cfg()
    model = TriplaneAutoencoder(cfg)
    images, K, T = _batch()
    uv = torch.tensor(pixel_grid(16, 24), dtype=torch.float32).reshape(-1, 2)[::7]  # (R, 2)
    o, d = pixel_rays(K[0, 0], T[0, 0], uv)
    out = model(images, K, T, o[None], d[None])
    R = uv.shape[0]
    assert out["rgb"].shape == (1, R, 3) and out["depth"].shape == (1, R) and out["opacity"].shape == (1, R)
    out["rgb"].mean().backward()
    assert model.encoder.proj.weight.grad.abs().sum() > 0
    assert model.lifting.sets[0].per_image.value_proj.weight.grad.abs().sum() > 0
    counts = parameter_counts(model)
    assert counts["total"] == counts["encoder"] + counts["lifting"] + counts["renderer"] + counts["fsq"]
    # lifting d 8, 2 heads x 2 points x 2 offsets, pe 6, FFN 16, C = D_f = 8: pos 36*8+8 + 8*8+8 = 368, plane 24,
    # per set 72 + (8*16+16) + (8*8+8) + 3*72 + 32 + (8*16+16 + 16*8+8) = 816, x2; output LNs 48 -> 2,072.
    # Renderer (D_f 8): 8*64+64 + 64*64+64 + 64*4+4 = 4,996, background 995 -> 5,991.
    assert counts["lifting"] == 2_072 and counts["renderer"] == 5_991
    assert model.grid_spec.shape == (8, 8, 4)


def test_autoencoder_fsq_codes():
    from tritool.model.autoencoder import TriplaneAutoencoder

    torch.manual_seed(0)
    model = TriplaneAutoencoder(_tiny_cfg(fsq_levels="[5,3]"), with_renderer=False)
    images, K, T = _batch(B=2)
    planes, codes = model.encode_with_codes(images, K, T)
    assert codes.xy.shape == (2, 8, 8) and codes.xz.shape == (2, 8, 4) and codes.yz.shape == (2, 8, 4)
    assert codes.xy.dtype == torch.int64 and int(codes.xy.min()) >= 0 and int(codes.xy.max()) < 15
    assert planes.xy.shape == (2, 8, 8, 8)
    torch.testing.assert_close(model.encode(images, K, T).xy, planes.xy)


def test_tokenizer_only_encode_without_renderer():
    from tritool.model.autoencoder import TriplaneAutoencoder

    model = TriplaneAutoencoder(_tiny_cfg(), with_renderer=False)
    images, K, T = _batch(N=3)
    planes = model.encode(images, K, T)
    assert [tuple(p.shape) for p in planes] == [(1, 8, 8, 8), (1, 8, 8, 4), (1, 8, 8, 4)]
    assert model.encode_with_codes(images, K, T)[1] is None
    with pytest.raises(RuntimeError):
        model.render(planes, torch.zeros(1, 1, 3), torch.ones(1, 1, 3))
