"""The existing triplane sampler and scene parametrisation (SPEC §2): axis order of the planes and exact
cell edges of the paper grid."""

import numpy as np
import pytest
import torch

from tritool.geometry.grid import (
    GridSpec,
    axis_ego_to_grid,
    axis_grid_to_ego,
    cell_centers_ego,
    ego_to_grid,
    ego_to_normalized,
    grid_to_ego,
)
from tritool.model.triplane import Triplane, inside_box, sample_triplane

# Non-square on purpose: Sx != Sy != Sz, so a transposed read lands on a different cell (or off the plane).
SPEC = GridSpec.scaled(12, 10, 8, extent_xy=40.0, inner_frac=0.5, inner_extent_xy=12.0)


def _planes(which: str, cell: tuple[int, int]) -> Triplane:
    """One channel; plane `which` is one-hot at `cell` (row, col), the other two planes are ones."""
    Sx, Sy, Sz = SPEC.shape
    shapes = {"xy": (Sx, Sy), "xz": (Sx, Sz), "yz": (Sy, Sz)}
    planes = {k: torch.ones(1, 1, *s) for k, s in shapes.items()}
    planes[which] = torch.zeros(1, 1, *shapes[which])
    planes[which][0, 0, cell[0], cell[1]] = 1.0
    return Triplane(planes["xy"], planes["xz"], planes["yz"])


def _read(planes: Triplane, ijk: tuple[int, int, int]) -> float:
    """Feature at the ego position (metres) of cell centre (ix, iy, iz), mapped with ego_to_normalized."""
    p_ego = torch.from_numpy(cell_centers_ego(SPEC)[ijk]).float()
    n = ego_to_normalized(p_ego[None, None], SPEC)
    return float(sample_triplane(planes, n)[0, 0, 0])


@pytest.mark.parametrize(
    "which, cell, hit, transposed",
    [
        # P_xy one-hot at (x=7, y=2): read at x-cell 7 / y-cell 2 (any z); transposed point x=2, y=7.
        ("xy", (7, 2), (7, 2, 5), (2, 7, 5)),
        # P_xz one-hot at (x=6, z=1): any y; transposed x=1, z=6.
        ("xz", (6, 1), (6, 3, 1), (1, 3, 6)),
        # P_yz one-hot at (y=5, z=0): any x; transposed y=0, z=5.
        ("yz", (5, 0), (9, 5, 0), (9, 0, 5)),
    ],
)
def test_one_hot_plane_reads_back_at_its_world_point(which, cell, hit, transposed):
    planes = _planes(which, cell)
    # A cell centre with align_corners=False reads exactly that cell (bilinear weight 1).
    assert _read(planes, hit) == pytest.approx(1.0, abs=1e-6)
    assert _read(planes, transposed) == pytest.approx(0.0, abs=1e-6)


def test_one_hot_xy_is_independent_of_z_and_neighbours_are_zero():
    planes = _planes("xy", (7, 2))
    for iz in range(SPEC.shape[2]):
        assert _read(planes, (7, 2, iz)) == pytest.approx(1.0, abs=1e-6)
    assert _read(planes, (8, 2, 0)) == pytest.approx(0.0, abs=1e-6)
    assert _read(planes, (7, 3, 0)) == pytest.approx(0.0, abs=1e-6)


def test_bilinear_halfway_between_cells_and_outside_box():
    planes = _planes("xy", (7, 2))
    c = cell_centers_ego(SPEC)
    # Halfway (in grid coordinates) between x-cells 7 and 8 is the x-cell edge g = 8: weight 1/2.
    g = torch.tensor([[[8.0, 2.5, 4.5]]], dtype=torch.float64)
    n = ego_to_normalized(grid_to_ego(g, SPEC).float(), SPEC)
    assert float(sample_triplane(planes, n)[0, 0, 0]) == pytest.approx(0.5, abs=1e-6)
    far = torch.tensor([[[c[7, 2, 0, 0], c[7, 2, 0, 1], 500.0]]], dtype=torch.float32)
    n_far = ego_to_normalized(far, SPEC)
    assert not bool(inside_box(n_far)[0, 0])
    assert float(sample_triplane(planes, n_far)[0, 0, 0]) == 0.0


# ------------------------------------------------------------------------------------------ grid mapping


PAPER = GridSpec.paper()


@pytest.mark.parametrize("axis_i", [0, 1])
def test_paper_xy_cell_edges(axis_i):
    axis = (PAPER.x, PAPER.y)[axis_i]
    g = np.array([0.0, 12.0, 48.0, 84.0, 96.0])
    m = np.array([-180.0, -36.0, 0.0, 36.0, 180.0])
    np.testing.assert_allclose(axis_grid_to_ego(g, axis), m, atol=1e-12)
    np.testing.assert_allclose(axis_ego_to_grid(m, axis), g, atol=1e-12)
    # Resolutions: 1 m/cell inside, 12 m/cell outside.
    assert axis_grid_to_ego(np.array([49.0]), axis)[0] == pytest.approx(1.0)
    assert axis_grid_to_ego(np.array([85.0]), axis)[0] == pytest.approx(48.0)
    assert axis_grid_to_ego(np.array([11.0]), axis)[0] == pytest.approx(-48.0)


def test_paper_z_cell_edges():
    g = np.array([0.0, 36.0, 48.0])
    m = np.array([-3.0, 15.0, 45.0])
    np.testing.assert_allclose(axis_grid_to_ego(g, PAPER.z), m, atol=1e-12)
    np.testing.assert_allclose(axis_ego_to_grid(m, PAPER.z), g, atol=1e-12)
    assert axis_grid_to_ego(np.array([1.0]), PAPER.z)[0] == pytest.approx(-2.5)  # 0.5 m/cell
    assert axis_grid_to_ego(np.array([37.0]), PAPER.z)[0] == pytest.approx(17.5)  # 2.5 m/cell


def test_paper_edges_through_3d_functions_and_normalised():
    p = torch.tensor([[36.0, -36.0, 15.0], [180.0, -180.0, -3.0], [-180.0, 180.0, 45.0]], dtype=torch.float64)
    g = ego_to_grid(p, PAPER)
    torch.testing.assert_close(g, torch.tensor([[84.0, 12.0, 36.0], [96.0, 0.0, 0.0], [0.0, 96.0, 48.0]],
                                               dtype=torch.float64))
    n = ego_to_normalized(p, PAPER)
    torch.testing.assert_close(n, torch.tensor([[0.75, -0.75, 0.5], [1.0, -1.0, -1.0], [-1.0, 1.0, 1.0]],
                                               dtype=torch.float64))


@pytest.mark.parametrize("axis_i", [0, 1, 2])
def test_round_trip_per_axis(axis_i):
    axis = (PAPER.x, PAPER.y, PAPER.z)[axis_i]
    g = np.linspace(-5.0, axis.cells + 5.0, 1001)  # includes extrapolation beyond the box
    np.testing.assert_allclose(axis_ego_to_grid(axis_grid_to_ego(g, axis), axis), g, atol=1e-9)
    m = np.linspace(-300.0, 300.0, 1001)
    np.testing.assert_allclose(axis_grid_to_ego(axis_ego_to_grid(m, axis), axis), m, atol=1e-9)


def test_round_trip_3d_torch():
    g = torch.rand(64, 3, dtype=torch.float64) * torch.tensor([96.0, 96.0, 48.0])
    torch.testing.assert_close(ego_to_grid(grid_to_ego(g, PAPER), PAPER), g)


def test_plane_axes_defined_once_match_their_names():
    from tritool.model.triplane import PLANE_AXES, PLANE_NORMALS, PLANES, plane_axes

    for name, (r, c), n in zip(PLANES, PLANE_AXES, PLANE_NORMALS):
        assert name == "xyz"[r] + "xyz"[c]
        assert {r, c, n} == {0, 1, 2}
        assert plane_axes(name) == (r, c)
