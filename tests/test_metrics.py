import math

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from tritool.metrics.image import mean_std, psnr, ssim


def test_psnr_closed_form():
    gt = np.full((8, 8, 3), 0.5)
    pred = gt + 0.1  # MSE = 0.01 -> 20 dB
    assert psnr(gt, pred) == pytest.approx(20.0)
    pred2 = gt.copy()
    pred2[0, 0, 0] += 0.8  # MSE = 0.64 / 192
    assert psnr(gt, pred2) == pytest.approx(10 * math.log10(192 / 0.64))
    assert psnr(gt, gt) == math.inf
    mask = np.zeros((8, 8), bool)
    mask[4:] = True  # the perturbed pixel is excluded
    assert psnr(gt, pred2, mask) == math.inf


def test_ssim_matches_skimage_wang_settings():
    rng = np.random.default_rng(0)
    gt = rng.uniform(size=(32, 40, 3))
    pred = np.clip(gt + rng.normal(0, 0.1, gt.shape), 0, 1)
    ref = structural_similarity(gt, pred, channel_axis=-1, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                use_sample_covariance=False)
    assert ssim(gt, pred) == ref
    assert ssim(gt, gt) == pytest.approx(1.0)
    # the default (non-Wang) settings give a different number: the pinning matters
    assert structural_similarity(gt, pred, channel_axis=-1, data_range=1.0) != pytest.approx(ref, abs=1e-4)


def test_mean_std_with_inf():
    assert mean_std([1.0, 3.0]) == (2.0, 1.0)
    m, s = mean_std([1.0, math.inf])
    assert m == math.inf and math.isnan(s)
