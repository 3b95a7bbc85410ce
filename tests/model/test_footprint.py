"""Where content lies: footprint statistics on a hand-made depth map (cpu-small grid)."""

import math

import numpy as np
import pytest

from tests.data.fixtures import R_FWD
from tritool.geometry import camera, se3
from tritool.model.presets import get_preset
from tritool.bench.footprint import footprint_statistics, pixel_footprints


def _camera():
    # 5 x 5 pixels, f = 10 px, principal point at the centre pixel; looking along ego +x from 1.5 m up
    return camera.make_K(10.0, 10.0, 2.0, 2.0), se3.make_T(R_FWD, [0.0, 0.0, 1.5])


def _depth():
    d = np.zeros((5, 5))
    d[0] = 0.0  # sky: no surface
    d[1:3] = 10.0  # x = 10 m: inner cells (|x|, |y| <= 24 m, z in [-3, 9] m)
    d[3] = 40.0  # x = 40 m: outer cells in x (9 m per cell)
    d[4] = 100.0  # x = 100 m: beyond the +-60 m box
    return d


def test_footprint_statistics_on_a_hand_made_depth_map():
    grid = get_preset("cpu-small").grid_spec()  # x, y: +-60 m, inner +-24 m at 2 m/cell; z: [-3, 9] at 1 m, to 25 m
    K, T = _camera()
    stats = footprint_statistics(_depth(), K, T, grid, n_samples=16)
    assert stats["shares"] == {"inner": 10 / 25, "outer": 5 / 25, "beyond": 10 / 25}
    assert stats["no_surface"] == 5 / 25 and stats["labelled"] == 20 / 25 and stats["pixels"] == 25
    # a sparse (LiDAR) label: row 0 has no point, which says nothing about sky; shares are of the 20 labelled
    sparse = footprint_statistics(_depth(), K, T, grid, n_samples=16, labelled_only=True)
    assert sparse["shares"] == {"inner": 10 / 20, "outer": 5 / 20, "beyond": 5 / 20}
    assert sparse["pixels"] == 20 and sparse["labelled"] == 20 / 25 and sparse["no_surface"] == 0.0
    assert sparse["bins"][3]["share"] == 10 / 20 and sparse["bins"][3]["pixels_per_cell"] == stats["bins"][3]["pixels_per_cell"]
    px = pixel_footprints(_depth(), K, T, grid, n_samples=16)
    # the centre pixel sees (10, 0, 1.5): footprint 10 m / 10 px = 1 m; cell (2 * 2 * 1)^(1/3) m
    assert px["footprint_m"][2, 2] == pytest.approx(1.0)
    assert px["cell_m"][2, 2] == pytest.approx(4 ** (1 / 3))
    assert px["pixels_per_cell"][2, 2] == pytest.approx(4 ** (1 / 3))
    # its ray runs along +x from t = 0.3 m (cell 16.15) to the box face at 60 m (cell 32): 15.85 cells
    assert px["samples_per_cell"][2, 2] == pytest.approx(16 / 15.85)
    assert px["sample_spacing_m"][2, 2] == pytest.approx(2.0 * 15.85 / 16)  # 2 m per cell of x
    # row 3, centre column: (40, 0, 1.5 - 4) -> an outer x cell of 9 m: (9 * 2 * 1)^(1/3)
    assert px["region"][3, 2] == 1 and px["cell_m"][3, 2] == pytest.approx(18 ** (1 / 3))
    assert np.isnan(px["footprint_m"][4, 2]) and np.isnan(px["footprint_m"][0, 0])
    by_bin = {(b["lo_m"], b["hi_m"]): b for b in stats["bins"]}
    ten = by_bin[(10.0, 20.0)]
    assert ten["share"] == ten["share_inner"] == 10 / 25 and ten["footprint_m"] == pytest.approx(1.0)
    assert by_bin[(40.0, 80.0)]["share_outer"] == 5 / 25 and by_bin[(80.0, 160.0)]["share_beyond"] == 5 / 25
    assert by_bin[(80.0, 160.0)]["footprint_m"] is None  # nothing of that bin inside the box
    assert math.isclose(sum(b["share"] for b in stats["bins"]) + stats["no_surface"], 1.0)


def test_footprint_shares_pool_over_frames_by_the_pixels_each_counted():
    """bench capacity pools a camera's frames: sparse labels weigh each frame by its labelled pixels, so
    10 inner of 20 labelled and 5 inner of 5 give 15 / 25, not the mean of 0.5 and 1.0."""
    from tritool.bench.capacity import _mean_stats

    K, T = _camera()
    grid = get_preset("cpu-small").grid_spec()
    a = footprint_statistics(_depth(), K, T, grid, n_samples=16, labelled_only=True)  # 20 labelled, 10 inner
    d = np.zeros((5, 5))
    d[2] = 10.0  # 5 labelled pixels, all inner
    b = footprint_statistics(d, K, T, grid, n_samples=16, labelled_only=True)
    assert (a["pixels"], a["shares"]["inner"], b["pixels"], b["shares"]["inner"]) == (20, 0.5, 5, 1.0)
    pooled = _mean_stats([a, b])
    assert pooled["pixels"] == 25 and pooled["shares"]["inner"] == pytest.approx(15 / 25)
    assert pooled["shares"]["beyond"] == pytest.approx(5 / 25) and pooled["labelled"] == pytest.approx((20 + 5) / 50)
