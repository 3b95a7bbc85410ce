"""Presets, exact JSON round trip, "a.b=value" overrides, parameter counts per part, and the assembly."""

import importlib.util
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
    parameter_counts,
)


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


def _lifting_params(c: LiftingConfig, in_channels: int, feat: int) -> int:
    """Hand count of TriplaneLifting's parameters (see tritool/model/lifting.py)."""
    d, f = c.dim, c.ffn_dim
    hzp = c.heads * (c.grid_offsets if c.variant == "grid" else c.pillar_points * c.pillar_offsets)
    pos = 6 * c.pe_freqs * d + d + d * d + d
    plane = 3 * d if c.variant == "pillar" else 0
    per_set = ((in_channels * d + d)              # value projection
               + (d * 2 * hzp + 2 * hzp)          # sampling offsets
               + (d * hzp + hzp)                  # attention weights
               + 3 * (d * d + d)                  # cross-image q, k, out
               + 4 * d                            # two LayerNorms
               + (d * f + f + f * d + d))         # FFN
    out = (d * feat + feat if d != feat else 0) + 3 * 2 * feat
    return pos + plane + c.sets * per_set + out


@pytest.mark.parametrize("name", sorted(PRESETS))
@pytest.mark.parametrize("variant", ["pillar", "grid"])
def test_lifting_parameter_count_by_hand(name, variant):
    cfg = get_preset(name, [f"lifting.variant={variant}"])
    if name == "paper" and variant == "grid":
        cfg = get_preset(name, ["lifting.variant=grid", "grid.sx=8", "grid.sy=8", "grid.sz=4"])  # same weights, tiny grid
    m = TriplaneLifting(cfg.lifting, cfg.grid_spec(), cfg.encoder.out_channels, cfg.feat_dim)
    assert sum(p.numel() for p in m.parameters()) == _lifting_params(cfg.lifting, cfg.encoder.out_channels, cfg.feat_dim)


def test_paper_lifting_count_value():
    """Paper-preset lifting (pillar, d = 192, 8 heads x 8 points x 1 offset, FFN 768): 1,010,880 parameters.

    pos MLP 42*192+192 + 192*192+192 = 45,312; plane embedding 576; per set: value 192*192+192 = 37,056,
    offsets 192*128+128 = 24,704, weights 192*64+64 = 12,352, q/k/out 3*37,056 = 111,168, LayerNorms 768,
    FFN 2*192*768+768+192 = 295,872 -> 481,920; two sets 963,840; output LayerNorms 1,152.
    The paper reports 6.5M for its 4 attention layers (internal widths not published).
    """
    cfg = get_preset("paper")
    assert 45_312 + 576 + 2 * 481_920 + 1_152 == 1_010_880
    assert _lifting_params(cfg.lifting, 192, 192) == 1_010_880


RENDER = importlib.util.find_spec("tritool.model.render") is not None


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


@pytest.mark.skipif(not RENDER, reason="tritool.model.render not in the tree yet")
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
    assert counts["lifting"] == _lifting_params(cfg.lifting, 8, 8) and counts["renderer"] > 0
    assert model.grid_spec.shape == (8, 8, 4)


FSQ = importlib.util.find_spec("tritool.model.fsq") is not None


@pytest.mark.skipif(not FSQ, reason="tritool.model.fsq not in the tree yet")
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
