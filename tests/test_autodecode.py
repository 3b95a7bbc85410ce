"""Auto-decoding (the capacity ladder's ceiling): re-fitting a scene whose planes are known."""

import numpy as np
import pytest
import torch

from tests.data.fixtures import R_BACK, R_FWD
from tests.engine_fixtures import TINY
from tritool.engine.autodecode import AutodecodeConfig, autodecode, converged_note, image_psnr, render_frames
from tritool.engine.config import get_fit_preset, override_fit
from tritool.geometry import camera, se3
from tritool.model.render import Renderer
from tritool.model.triplane import Triplane

H, W = 16, 24


def _config():
    return override_fit(get_fit_preset("cpu-small"), TINY + ["train.rays_per_step=384", "train.warmup_steps=10"])


def _known_scene(cfg):
    """Two cameras (front, back) rendering planes 1 + 0.5 N(0, 1) through a seeded random renderer: a scene
    the model family represents exactly, with a per-pixel pattern (not a flat colour)."""
    torch.manual_seed(3)
    grid = cfg.model.grid_spec()
    renderer = Renderer(cfg.model.render, grid, cfg.model.feat_dim).eval()
    with torch.no_grad():  # a random decoder is nearly grey: sharper colours and surfaces make a pattern to fit
        renderer.decoder.out.weight[:3].mul_(30.0)
    D, (Sx, Sy, Sz) = cfg.model.feat_dim, grid.shape
    g = torch.Generator().manual_seed(4)
    planes = Triplane(*(1.0 + 0.5 * torch.randn(1, D, a, b, generator=g) for a, b in ((Sx, Sy), (Sx, Sz), (Sy, Sz))))
    K = torch.tensor(np.stack([camera.make_K(14.0, 14.0, (W - 1) / 2, (H - 1) / 2)] * 2), dtype=torch.float32)
    T = torch.tensor(np.stack([se3.make_T(R_FWD, [1.0, 0, 1.5]), se3.make_T(R_BACK, [-1.0, 0, 1.5])]),
                     dtype=torch.float32)
    frame = {"K": K, "T_ego_cam": T}
    frame["images"] = render_frames(renderer, planes, [dict(frame, images=torch.zeros(2, 3, H, W))])[0][0]
    return frame


def test_autodecode_refits_a_scene_with_known_planes():
    cfg = _config()
    frame = _known_scene(cfg)
    gt = frame["images"]
    mean_colour = gt.mean(dim=(-2, -1), keepdim=True).expand_as(gt)
    floor = image_psnr(mean_colour, gt)
    assert float(gt.std(dim=(-2, -1)).min()) > 0.05  # a pattern in every image and channel, not a flat one
    res = autodecode([frame], cfg, AutodecodeConfig(steps=300, lr_planes=3e-2, eval_every=100))
    psnrs = [p["psnr"] for p in res.curve]
    assert [p["step"] for p in res.curve] == [0, 100, 200, 300] and res.steps == 300
    # measured 11.5 -> 32.7 -> 36.8 -> 39.3 dB over 300 steps (mean colour 21.6 dB); it must reach 33
    assert psnrs[-1] >= 33.0 and psnrs[-1] > floor + 10.0, (psnrs, floor)
    assert psnrs[-1] > psnrs[1] > psnrs[0]
    rgb, depth, opacity = render_frames(res.renderer, res.planes([0]), [frame])
    assert image_psnr(rgb, gt[None]) == pytest.approx(psnrs[-1], abs=1e-9)
    assert res.planes.floats_per_frame == 8 * (8 * 8 + 8 * 4 + 8 * 4)
    assert res.cpu_seconds > 0 and converged_note(res.curve)["over_steps"] == 100


def test_autodecode_is_deterministic_and_shares_one_renderer_across_frames():
    cfg = _config()
    f0 = _known_scene(cfg)
    f1 = dict(f0, images=f0["images"].flip(-1))
    a = autodecode([f0, f1], cfg, AutodecodeConfig(steps=6, eval_every=3))
    b = autodecode([f0, f1], cfg, AutodecodeConfig(steps=6, eval_every=3))
    assert [p["psnr"] for p in a.curve] == [p["psnr"] for p in b.curve]
    assert a.planes.xy.shape[0] == 2 and torch.equal(a.planes.xy, b.planes.xy)
    with pytest.raises(ValueError, match="same cameras and size"):
        autodecode([f0, dict(f0, images=f0["images"][:1])], cfg, AutodecodeConfig(steps=1))
