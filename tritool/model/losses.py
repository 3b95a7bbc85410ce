"""Reconstruction loss (paper eq. 3, SPEC §4): L = λ_LPIPS LPIPS(I, Î) + λ_1 |I - Î|_1 (+ λ_d |d - d̂|_1).

- L1: mean absolute error over random rays and RGB channels (images in [0, 1]).
- LPIPS: AlexNet trunk + v0.1 linear heads (tritool.model.lpips_weights, offline), on rendered patches
  (N, 3, P, P) in [0, 1], scaled to [-1, 1] here; averaged over patches. LPIPS needs spatial context, so it
  gets patches (e.g. 32 x 32, see render.rays.sample_patches) while L1 gets scattered rays.
- Depth (appendix B): mean |d - d̂| over rays whose label is > 0 (0 = no label); 0 when a batch has none.

The frozen LPIPS network is kept out of this module's parameters and state_dict (checkpoints do not carry
third-party weights; they are rebuilt from the local cache) and follows the inputs' device.
"""

from __future__ import annotations

import torch
import torch.nn as nn


def l1_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean |pred - target| over all elements."""
    return (pred - target).abs().mean()


def masked_depth_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean |pred - target| where target > 0; exactly 0 (still differentiable) where nothing is labelled."""
    mask = target > 0
    n = mask.sum()
    return torch.where(mask, (pred - target).abs(), torch.zeros_like(pred)).sum() / n.clamp(min=1)


class ReconstructionLoss(nn.Module):
    """forward(pred_rgb (B, R, 3), target_rgb (B, R, 3), pred_patches (N, 3, P, P) | None, target_patches,
    pred_depth (B, R) | None, target_depth (B, R) | None) -> (total, parts).

    parts: {"l1", "lpips", "depth", "total"} as detached tensors (terms with weight 0 or no inputs are 0).
    `lpips_random_trunk=True` builds LPIPS without the AlexNet weights (smoke tests only: meaningless values).
    """

    def __init__(self, lambda_lpips: float = 0.5, lambda_l1: float = 0.5, lambda_depth: float = 0.0,
                 lpips_net: str = "alex", lpips_random_trunk: bool = False, lpips_sdist=None):
        super().__init__()
        self.lambda_lpips = lambda_lpips
        self.lambda_l1 = lambda_l1
        self.lambda_depth = lambda_depth
        self.lpips_net = lpips_net
        self._lpips_args = dict(net=lpips_net, sdist=lpips_sdist, random_trunk=lpips_random_trunk)
        self._lpips: list[nn.Module] = []  # a list keeps it out of parameters() / state_dict()
        if lambda_lpips > 0:
            self.lpips_module()  # fail at construction, not at the first step, when weights are missing

    def lpips_module(self, device: torch.device | None = None) -> nn.Module:
        if not self._lpips:
            from tritool.model.lpips_weights import build_lpips

            self._lpips.append(build_lpips(**self._lpips_args))
        net = self._lpips[0]
        if device is not None and net.scaling_layer.shift.device != device:
            self._lpips[0] = net = net.to(device)
        return net

    def lpips(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Mean LPIPS of image pairs (N, 3, H, W) in [0, 1]."""
        net = self.lpips_module(pred.device)
        return net(pred * 2.0 - 1.0, target * 2.0 - 1.0).mean()

    def forward(self, pred_rgb: torch.Tensor, target_rgb: torch.Tensor,
                pred_patches: torch.Tensor | None = None, target_patches: torch.Tensor | None = None,
                pred_depth: torch.Tensor | None = None, target_depth: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        zero = pred_rgb.new_zeros(())
        l1 = l1_loss(pred_rgb, target_rgb) if self.lambda_l1 > 0 else zero
        lp = zero
        if self.lambda_lpips > 0 and pred_patches is not None:
            lp = self.lpips(pred_patches, target_patches)
        depth = zero
        if self.lambda_depth > 0 and pred_depth is not None and target_depth is not None:
            depth = masked_depth_l1(pred_depth, target_depth)
        total = self.lambda_l1 * l1 + self.lambda_lpips * lp + self.lambda_depth * depth
        parts = {"l1": l1.detach(), "lpips": lp.detach(), "depth": depth.detach(), "total": total.detach()}
        return total, parts
