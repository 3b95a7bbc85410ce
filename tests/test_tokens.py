import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tritool.cli.app import app
from tritool.errors import TritoolError
from tritool.geometry.se3 import make_T, quat_wxyz_to_R
from tritool.geometry.grid import GridSpec
from tritool.model.triplane import Triplane, sample_triplane
from tritool.tokens.budget import token_budget
from tritool.tokens.patchify import TokenLayout, TriplaneTokenizer, patchify_plane, patchify_triplane, unpatchify_plane
from tritool.tokens.trajectory import sample_trajectory


@pytest.mark.parametrize("patch,half,per_plane,total,per_image", [
    ((8, 8, 8), False, {"xy": 144, "xz": 72, "yz": 72}, 288, 72),
    ((8, 8, 8), True, {"xy": 72, "xz": 36, "yz": 72}, 180, 45),
    ((4, 6, 6), False, {"xy": 384, "xz": 192, "yz": 128}, 704, 176),
    ((4, 6, 6), True, {"xy": 192, "xz": 96, "yz": 128}, 416, 104),
])
def test_paper_token_budgets(patch, half, per_plane, total, per_image):
    b = token_budget((96, 96, 48), patch, half, cams=4)
    assert b["per_plane"] == per_plane and b["per_timestep"] == total and b["per_image"] == per_image
    assert b["baseline_per_timestep"] == 640


def test_halfplane_savings_match_spec_not_paper_text():
    full = {p: token_budget(patch=p)["per_timestep"] for p in [(8, 8, 8), (4, 6, 6)]}
    half = {p: token_budget(patch=p, halfplane=True)["per_timestep"] for p in full}
    assert 1 - half[(8, 8, 8)] / full[(8, 8, 8)] == pytest.approx(0.375)
    assert 1 - half[(4, 6, 6)] / full[(4, 6, 6)] == pytest.approx(0.409, abs=1e-3)


def test_bad_patch_sizes():
    with pytest.raises(TritoolError, match="p_y=5 does not divide the plane P_xy"):
        token_budget(patch=(8, 5, 8))
    with pytest.raises(TritoolError, match="halfplane"):
        token_budget((96, 96, 48), (32, 8, 8), halfplane=True)


def test_patchify_round_trip_and_marker():
    g = torch.Generator().manual_seed(0)
    D, grid, patch = 3, (8, 12, 4), (4, 6, 2)
    planes = Triplane(torch.randn(2, D, 8, 12, generator=g), torch.randn(2, D, 8, 4, generator=g),
                      torch.randn(2, D, 12, 4, generator=g))
    layout = TokenLayout(grid, patch, False, D)
    toks = patchify_triplane(planes, layout)
    assert toks["xy"].shape == (2, 4, 4 * 6 * D)
    for name, p in zip(("xy", "xz", "yz"), planes):
        _, rows, cols, pi, pj = layout.plane(name)
        torch.testing.assert_close(unpatchify_plane(toks[name], D, pi, pj, rows, cols), p, rtol=0, atol=0)
    # Marker: channel 2 of P_xz cell (x=5, z=3) -> patch row 5//4=1, col 3//2=1, in-patch (1, 1).
    xz = torch.zeros(1, D, 8, 4)
    xz[0, 2, 5, 3] = 7.0
    planes1 = Triplane(torch.zeros(1, D, 8, 12), xz, torch.zeros(1, D, 12, 4))
    flat = torch.cat([patchify_triplane(planes1, layout)[p].reshape(-1) for p in ("xy", "xz", "yz")])
    table = layout.table()
    assert table.index(("xz", 1, 1)) == 4 + 3  # 4 xy tokens, then row-major in xz (2 cols)
    tok_index = table.index(("xz", 1, 1))
    feat = (1 * 2 + 1) * D + 2
    sizes = [layout.feature_dim(p) * layout.counts()[p] for p in ("xy", "xz", "yz")]
    hit = torch.nonzero(flat).flatten().tolist()
    assert hit == [sizes[0] + (tok_index - 4) * layout.feature_dim("xz") + feat]


def test_halfplane_drops_exactly_x_negative_half():
    """Halfplane keeps exactly the cells whose centre has ego x >= 0, per GridSpec (the paper grid): planes
    hold each cell centre's ego x, the renderer's sampler reads that value back at an ego point (so rows
    really are ego x in the convention the model uses), and the kept tokens carry all x >= 0 cells only."""
    from tritool.geometry.grid import cell_centers_ego, ego_to_normalized

    spec = GridSpec.paper()
    Sx, Sy, Sz = spec.shape
    x_centre = torch.from_numpy(cell_centers_ego(spec)[..., 0]).float()  # (Sx, Sy, Sz) ego x of each cell centre
    planes = Triplane(x_centre[:, :, 0][None, None], x_centre[:, 0, :][None, None], torch.zeros(1, 1, Sy, Sz))
    # read back through the sampler at ego points (a cell centre at +0.5 m and at -20.5 m): rows are ego x
    pts = torch.tensor([[[0.5, 3.5, 1.25], [-20.5, -7.5, 1.25]]])
    n = ego_to_normalized(pts, spec)
    ones = planes._replace(yz=torch.ones(1, 1, Sy, Sz))
    for probe in (ones._replace(xz=torch.ones(1, 1, Sx, Sz)), ones._replace(xy=torch.ones(1, 1, Sx, Sy))):
        torch.testing.assert_close(sample_triplane(probe, n).flatten(), torch.tensor([0.5, -20.5]))
    layout = TokenLayout(spec.shape, (8, 8, 8), True, 1)
    toks = patchify_triplane(planes, layout)
    for name, plane in (("xy", planes.xy), ("xz", planes.xz)):
        kept = toks[name].reshape(-1)
        assert bool((kept >= 0).all())  # nothing behind the ego
        assert kept.numel() == int((plane >= 0).sum()) == plane.numel() // 2  # and all of the front half
        assert sorted(kept.tolist()) == sorted(plane[plane >= 0].tolist())
    assert [t for t in layout.table() if t[0] == "xy"][0] == ("xy", Sx // 8 // 2, 0)


def test_tokenizer_shapes():
    layout = TokenLayout((8, 8, 4), (4, 4, 2), True, 5)
    tok = TriplaneTokenizer(layout, d_ar=16)
    planes = Triplane(torch.randn(2, 5, 8, 8), torch.randn(2, 5, 8, 4), torch.randn(2, 5, 8, 4))
    out = tok(planes)
    assert out.shape == (2, sum(layout.counts().values()), 16) and tok.positions.shape == (out.shape[1], 3)


def test_trajectory_of_an_ego_heading_along_world_y():
    # Ego drives +y in the world at 1 m per 0.1 s, heading +90 deg (facing +y): in the ego frame the future is +x.
    R = quat_wxyz_to_R([math.sqrt(0.5), 0, 0, math.sqrt(0.5)])
    poses = np.stack([make_T(R, [5.0, float(i), 0.0]) for i in range(5)])
    stamps = 1_000_000_000 + np.arange(5, dtype=np.int64) * 100_000_000
    tr = sample_trajectory(stamps, poses, int(stamps[1]), past_steps=2, future_steps=4)  # -0.3 .. +0.4 s
    assert tr["valid"].tolist() == [False, True, True, True, True, True, False]
    np.testing.assert_allclose(tr["xy"][1:6], [[-1, 0], [0, 0], [1, 0], [2, 0], [3, 0]], atol=1e-12)
    np.testing.assert_allclose(tr["yaw"][1:6], 0, atol=1e-12)


def test_tokens_info_cli():
    r = CliRunner().invoke(app, ["tokens-info", "--patch", "8,8,8", "--halfplane", "--cams", "4"])
    assert r.exit_code == 0, r.output
    assert "180" in r.output and "45" in r.output
    r = CliRunner().invoke(app, ["tokens-info", "--patch", "4,6,6"])
    assert r.exit_code == 0 and "704" in r.output
    r = CliRunner().invoke(app, ["tokens-info", "--patch", "7,8,8"])
    assert r.exit_code == 2 and "does not divide" in r.output
