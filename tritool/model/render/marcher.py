"""Alpha compositing of samples along rays (NeRF quadrature, Mildenhall et al. 2020; paper §3.3).

Density sigma is per metre and deltas are bin widths in metres, so optical depth tau_k = sigma_k delta_k,
alpha_k = 1 - exp(-tau_k), transmittance before bin k T_k = exp(-sum_{j<k} tau_j), weight w_k = T_k alpha_k.
Transmittance is computed from the summed optical depth (not a cumulative product of 1 - alpha), which is
exact for piecewise-constant density and cannot underflow to a wrong non-zero value.
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class Composite(NamedTuple):
    weights: torch.Tensor  # (..., S)
    rgb: torch.Tensor  # (..., 3) sum_k w_k c_k (no background yet)
    depth: torch.Tensor  # (..., ) expected depth, leftover transmittance placed at `t_background`
    opacity: torch.Tensor  # (..., ) 1 - exp(-sum_k tau_k) = sum_k w_k
    transmittance: torch.Tensor  # (..., S) T_k, before each bin


def composite(sigma: torch.Tensor, rgb: torch.Tensor, edges: torch.Tensor, t: torch.Tensor,
              t_background: torch.Tensor) -> Composite:
    """Volume-render one set of samples.

    sigma (..., S) >= 0 per metre, rgb (..., S, 3), edges (..., S+1) bin edges in metres, t (..., S)
    sample depths, t_background (...) the depth assigned to what the samples leave unabsorbed (the box exit:
    sky and far scenery sit there for the depth output).
    """
    tau = sigma * (edges[..., 1:] - edges[..., :-1])
    acc = tau.cumsum(dim=-1)
    acc_before = torch.cat([torch.zeros_like(acc[..., :1]), acc[..., :-1]], dim=-1)
    transmittance = torch.exp(-acc_before)
    weights = transmittance * -torch.expm1(-tau)
    opacity = -torch.expm1(-acc[..., -1])
    out_rgb = (weights[..., None] * rgb).sum(dim=-2)
    depth = (weights * t).sum(dim=-1) + (1.0 - opacity) * t_background
    return Composite(weights=weights, rgb=out_rgb, depth=depth, opacity=opacity, transmittance=transmittance)
