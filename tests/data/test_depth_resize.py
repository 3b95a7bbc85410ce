"""resize_depth: depth labels at the training size, sparse (LiDAR) labels kept (issue 24 item 1)."""

import cv2
import numpy as np

from tritool.data.dataset import resize_depth


def test_hand_case_fills_holes_with_the_nearest_label_inside_the_pixel():
    d = np.zeros((8, 12), np.float32)
    d[1, 1], d[1, 2], d[6, 9] = 5.0, 3.0, 7.0  # source pixels 4x4 per output pixel
    d[2, 5] = 4.0
    out = resize_depth(d, (2, 3))
    # output (0, 0) covers rows 0-3, cols 0-3: nearest of 5 and 3; (0, 1) covers cols 4-7: 4; (1, 2): 7
    np.testing.assert_array_equal(out, [[3.0, 4.0, 0.0], [0.0, 0.0, 7.0]])


def test_a_label_under_the_pixel_centre_wins_and_dense_labels_are_unchanged():
    d = np.zeros((4, 4), np.float32)
    d[1, 1], d[0, 0] = 9.0, 2.0  # centre sample of output (0, 0) at 2x is source (1, 1): floor((0 + .5) * 2)
    assert resize_depth(d, (2, 2))[0, 0] == 9.0
    dense = np.random.default_rng(0).uniform(1, 50, (160, 256)).astype(np.float32)
    for hw in [(64, 96), (320, 512)]:  # down and up: INTER_NEAREST_EXACT exactly
        np.testing.assert_array_equal(resize_depth(dense, hw),
                                      cv2.resize(dense, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST_EXACT))


def test_sparse_lidar_like_labels_survive_a_20x_downscale():
    big = np.zeros((1216, 1936), np.float32)
    rng = np.random.default_rng(1)
    big.flat[rng.integers(0, big.size, 5000)] = rng.uniform(1, 80, 5000)
    nearest = cv2.resize(big, (96, 64), interpolation=cv2.INTER_NEAREST_EXACT)
    out = resize_depth(big, (64, 96))
    assert np.count_nonzero(nearest) < 50 and np.count_nonzero(out) > 3000
    assert set(np.unique(out[out > 0])) <= set(np.unique(big[big > 0]))  # labels moved, never blended
