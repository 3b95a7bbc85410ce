"""Small MLPs that turn triplane features into colour and density (paper §3.3, EG3D-style decoder), and a
background MLP on ray direction for what the box does not absorb (SPEC §4)."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    """exp with its argument clamped to <= 15 (forward and backward), against overflow early in training."""
    return torch.exp(x.clamp(max=15.0))


def inverse_density_activation(sigma: float, activation: str) -> float:
    """Pre-activation giving density `sigma` (per metre) under `activation`."""
    if activation == "softplus":
        return math.log(math.expm1(sigma))
    if activation == "trunc_exp":
        return math.log(sigma)
    raise ValueError(f"unknown density activation {activation!r}")


class TriplaneDecoder(nn.Module):
    """Aggregated triplane feature (..., D) -> rgb (..., 3) in (0, 1) (sigmoid) and density (...) >= 0 per metre.

    `layers` hidden layers of width `hidden` with ReLU. At initialisation every point decodes to roughly
    grey (rgb bias 0) and density `init_density` (output bias set through the inverse activation): a ray
    across 20 m of box then starts at opacity 1 - exp(-20 * 0.05) = 0.63, so both colour and background
    get gradient. The features must be O(1) for that: the product of three planes is, when each plane is
    (e.g. LayerNorm-ed encoder output); planes initialised at ~0.1 would make it ~1e-3 and the decoder
    would start blind to them.
    """

    def __init__(self, feat_dim: int, hidden: int = 64, layers: int = 2, density_activation: str = "softplus",
                 init_density: float = 0.05):
        super().__init__()
        if layers < 1:
            raise ValueError("decoder needs at least one hidden layer")
        dims = [feat_dim] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(dims, dims[1:]):
            blocks += [nn.Linear(a, b), nn.ReLU(inplace=True)]
        self.hidden = nn.Sequential(*blocks)
        self.out = nn.Linear(hidden, 4)  # rgb logits (3) + density pre-activation (1)
        self.density_activation = density_activation
        with torch.no_grad():
            self.out.bias.zero_()
            self.out.bias[3] = inverse_density_activation(init_density, density_activation)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # Linear layers on a 2-D (points, D) view: on CPU a (1, M, D) input makes autograd copy every
        # activation in backward (measured 1.7x slower for a 32k-point chunk).
        raw = self.out(self.hidden(features.reshape(-1, features.shape[-1]))).view(*features.shape[:-1], 4)
        rgb = torch.sigmoid(raw[..., :3])
        pre = raw[..., 3]
        sigma = F.softplus(pre) if self.density_activation == "softplus" else trunc_exp(pre)
        return rgb, sigma


class BackgroundMLP(nn.Module):
    """Ray direction (..., 3) (any length) -> rgb (..., 3) in (0, 1): the sky / scenery beyond the box.

    Input: the unit direction and sin/cos of 2^k pi d for k < n_freqs (NeRF positional encoding), so the
    sky can vary faster than linearly with direction.
    """

    def __init__(self, hidden: int = 32, n_freqs: int = 4):
        super().__init__()
        self.register_buffer("freqs", (2.0 ** torch.arange(n_freqs)) * math.pi, persistent=False)
        in_dim = 3 + 6 * n_freqs
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 3))

    def encode(self, dirs: torch.Tensor) -> torch.Tensor:
        d = F.normalize(dirs, dim=-1)
        x = (d[..., None, :] * self.freqs[:, None]).flatten(-2)  # (..., 3 * n_freqs)
        return torch.cat([d, torch.sin(x), torch.cos(x)], dim=-1)

    def forward(self, dirs: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.mlp(self.encode(dirs)))
