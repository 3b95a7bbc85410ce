"""Pinned image metrics (SPEC §6). Every report states these settings (`METRIC_SETTINGS`).

PSNR = 10 log10(1 / MSE) on RGB in [0, 1], per image; identical images give MSE 0 and PSNR = +inf,
reported as inf in JSON/CSV and excluded from nothing (means that include an inf are inf, stated).
SSIM = skimage.metrics.structural_similarity with the Wang et al. settings below, per image.
LPIPS = AlexNet, v0.1 linear heads, inputs scaled to [-1, 1] (optional).
Masks (True = pixel counts) restrict PSNR to the kept pixels and SSIM to the mean of the SSIM map there.
"""

from __future__ import annotations

import math

import numpy as np
from skimage.metrics import structural_similarity

SSIM_KWARGS = dict(channel_axis=-1, data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
METRIC_SETTINGS = {
    "psnr": "10*log10(1/MSE), RGB in [0,1], per image then mean/std over images; identical images -> inf",
    "ssim": "skimage.metrics.structural_similarity(gt, pred, channel_axis=-1, data_range=1.0, "
            "gaussian_weights=True, sigma=1.5, use_sample_covariance=False), per image",
    "lpips": "lpips.LPIPS(net='alex', version='0.1'), inputs scaled to [-1, 1], per image",
}


def psnr(gt: np.ndarray, pred: np.ndarray, mask: np.ndarray | None = None) -> float:
    """gt, pred (H, W, 3) float in [0, 1]; mask (H, W) bool or None."""
    diff = (np.asarray(gt, np.float64) - np.asarray(pred, np.float64)) ** 2
    mse = float(diff[mask].mean()) if mask is not None else float(diff.mean())
    return math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse)


def ssim(gt: np.ndarray, pred: np.ndarray, mask: np.ndarray | None = None) -> float:
    gt = np.asarray(gt, np.float64)
    pred = np.asarray(pred, np.float64)
    if mask is None:
        return float(structural_similarity(gt, pred, **SSIM_KWARGS))
    _, smap = structural_similarity(gt, pred, full=True, **SSIM_KWARGS)
    return float(smap.mean(axis=-1)[mask].mean())


def mean_std(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return math.nan, math.nan
    if np.isinf(a).any():
        return math.inf, math.nan
    return float(a.mean()), float(a.std())
