"""points_depth_image: LiDAR points -> sparse camera-z depth, against hand-computed pixels."""

import numpy as np
import pytest

from tritool.geometry import se3
from tritool.geometry.depth import points_depth_image

# fx 100, fy 100, skew 2, principal point (50, 40); a 100 x 80 image
K_SKEW = np.array([[100.0, 2.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])


def test_hand_computed_pixel_with_skew():
    # camera frame = frame a. x/z = 0.05, y/z = -0.1: u = 100*0.05 + 2*(-0.1) + 50 = 54.8, v = -10 + 40 = 30
    d = points_depth_image(np.array([[0.1, -0.2, 2.0]]), np.eye(4), K_SKEW, 100, 80)
    assert d.shape == (80, 100) and d.dtype == np.float32
    assert d[30, 55] == 2.0 and np.count_nonzero(d) == 1


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_nearest_point_wins_whatever_the_order(order):
    # (0.2, -0.4, 4) projects exactly where (0.1, -0.2, 2) does, twice as far
    pts = np.array([[0.1, -0.2, 2.0], [0.2, -0.4, 4.0]])[list(order)]
    d = points_depth_image(pts, np.eye(4), K_SKEW, 100, 80)
    assert d[30, 55] == 2.0 and np.count_nonzero(d) == 1


def test_behind_the_camera_and_outside_the_image_are_dropped():
    K = np.array([[100.0, 0.0, 49.5], [0.0, 100.0, 39.5], [0.0, 0.0, 1.0]])
    pts = np.array([
        [0.1, -0.2, -2.0],  # behind
        [0.0, 0.0, 0.0],  # at the centre of projection
        [-0.5, 0.0, 1.0],  # u = -0.5: left edge of column 0, kept; v = 39.5: top edge of row 40
        [0.5, 0.0, 1.0],  # u = 99.5 = W - 0.5: right edge of column 99, outside
        [0.0, -0.395, 1.0],  # u = 49.5 -> column 50, v = 0.0: row 0
        [0.0, 0.41, 1.0],  # v = 80.5: outside
        [np.nan, 0.0, 1.0],  # not a point
        [0.3, 0.2, 5.0],  # u = 55.5 -> column 56, v = 43.5 -> row 44
    ])
    d = points_depth_image(pts, np.eye(4), K, 100, 80)
    assert {(int(r), int(c)): float(d[r, c]) for r, c in zip(*np.nonzero(d))} == {
        (40, 0): 1.0, (0, 50): 1.0, (44, 56): 5.0}


def test_points_in_another_frame_go_through_T_a_cam():
    # camera at a-frame (1, 0, 1.5) looking along a's +x (x_cam = -y_a, y_cam = -z_a, z_cam = x_a)
    T_a_cam = se3.make_T(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0.0]]), [1.0, 0.0, 1.5])
    K = np.array([[100.0, 0.0, 49.5], [0.0, 100.0, 39.5], [0.0, 0.0, 1.0]])
    # a-point (11, -1, 1): camera (1, 0.5, 10) -> u = 10 + 49.5 = 59.5 -> column 60, v = 5 + 39.5 = 44.5 -> row 45
    d = points_depth_image(np.array([[11.0, -1.0, 1.0], [-3.0, 0.0, 1.5]]), T_a_cam, K, 100, 80)
    assert d[45, 60] == 10.0 and np.count_nonzero(d) == 1


def test_float32_points_give_the_float64_answer():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-20, -5, 1], [20, 5, 60], size=(2000, 3))
    a = points_depth_image(pts, np.eye(4), K_SKEW, 100, 80)
    b = points_depth_image(pts.astype(np.float32).astype(np.float64), np.eye(4), K_SKEW, 100, 80)
    c = points_depth_image(pts.astype(np.float32), np.eye(4), K_SKEW, 100, 80)
    np.testing.assert_array_equal(b, c)
    assert np.count_nonzero(a) > 100 and np.abs(a - c).max() < 1e-4
