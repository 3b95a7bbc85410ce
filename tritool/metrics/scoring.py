"""Scoring rows and their summaries: the one path eval-recon and the capacity ladder score images by.

A row is one image (one camera of one frame at one size) scored by one method: `score_image` gives its
metrics (the pinned ones of tritool.metrics.image, LPIPS when a network is given), the caller adds what
names the image. `summary` reduces the rows of a group to the numbers every summary entry carries: how many
images and distinct frames, mean and std per metric, and the mean per camera.
"""

from __future__ import annotations

import numpy as np
import torch

from tritool.errors import TritoolError
from tritool.metrics.image import mean_std, psnr, ssim

SSIM_MIN_SIDE = 11  # skimage's window for gaussian_weights=True, sigma=1.5: 2 * int(3.5 * 1.5 + 0.5) + 1


def check_score_sizes(sizes, option: str = "resolution") -> None:
    """Every (H, W) a score is taken at is large enough for SSIM's window; else a one-line TritoolError."""
    for H, W in sizes:
        if min(H, W) < SSIM_MIN_SIDE:
            raise TritoolError(f"{option} {H}x{W}: SSIM's Gaussian window (sigma 1.5) needs at least "
                               f"{SSIM_MIN_SIDE} pixels per side")


def score_image(gt: np.ndarray, pred: np.ndarray, keep: np.ndarray | None = None, lpips=None,
                device="cpu") -> dict[str, float]:
    """gt, pred (H, W, 3) float64 in [0, 1]; keep (H, W) bool (True = the pixel counts) or None.
    {"psnr", "ssim"} and "lpips" when `lpips` (an LPIPS network on `device`) is given; LPIPS sees whole images."""
    out = {"psnr": psnr(gt, pred, keep), "ssim": ssim(gt, pred, keep)}
    if lpips is not None:
        out["lpips"] = _lpips(lpips, gt, pred, device)
    return out


def _lpips(fn, gt, pred, device) -> float:
    a = torch.from_numpy(np.ascontiguousarray(gt)).permute(2, 0, 1)[None].float().to(device) * 2 - 1
    b = torch.from_numpy(np.ascontiguousarray(pred)).permute(2, 0, 1)[None].float().to(device) * 2 - 1
    with torch.no_grad():
        return float(fn(a, b).reshape(()))


def metric_means(rows: list[dict], metrics) -> dict[str, float]:
    """{"<metric>_mean"} over the rows (mean_std: nan for none, inf when any is inf)."""
    return {f"{m}_mean": mean_std([r[m] for r in rows])[0] for m in metrics}


def summary(rows: list[dict], metrics, cameras, every_camera: bool = True) -> dict:
    """images, frames (distinct (scene, frame_index)), <metric>_mean / _std, and per_camera: camera ->
    metric_means of its rows, for every camera of `cameras` (every_camera) or only those with rows."""
    out = {"images": len(rows), "frames": len({(r["scene"], r["frame_index"]) for r in rows})}
    for m in metrics:
        out[f"{m}_mean"], out[f"{m}_std"] = mean_std([r[m] for r in rows])
    out["per_camera"] = {c: metric_means([r for r in rows if r["camera"] == c], metrics) for c in cameras
                         if every_camera or any(r["camera"] == c for r in rows)}
    return out
