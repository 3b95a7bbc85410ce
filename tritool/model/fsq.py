"""Finite Scalar Quantization (Mentzer et al. 2023, "Finite Scalar Quantization: VQ-VAE Made Simple"), SPEC §5.

z (..., dim) -> Linear -> (..., d) with d = len(levels) -> bound each dim i to L_i levels with tanh ->
round (straight-through gradient) -> codes in [-1, 1] -> Linear -> z_q (..., dim).

Bounding (as in the paper's reference code, with atanh for the shift so that bound(0) = 0 exactly):
    half_l = (L - 1) (1 - eps) / 2,  offset = 0.5 if L even else 0,  shift = atanh(offset / half_l)
    bound(z) = tanh(z + shift) half_l - offset  in (-(L-1)/2 - offset, (L-1)/2 - offset)
so round(bound(z)) takes exactly L integer values: {-(L-1)/2..(L-1)/2} for odd L, {-L/2..L/2-1} for even L
(the half-offset). Codes are those integers divided by L // 2.

Initialisation: project_out's bias starts at `out_bias`, the continuous planes' mean (the lifting's output
LayerNorm bias, 1 in the presets), so quantised planes start where the continuous ones do: ~1 per channel,
the renderer's product f_xy f_xz f_yz ~1. With a zero-mean bias they start at ~0 and the product at
~0.05-0.1, which starves the decoder and the three planes of gradient (tests/model/test_fsq.py).

Index (mixed radix, **dimension 0 least significant**): digit_i = round(code_i (L_i // 2) + L_i // 2) in
[0, L_i), index = sum_i digit_i basis_i with basis_i = prod_{j<i} L_j (basis_0 = 1), in [0, prod L).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from tritool.model.precision import float32_geometry, full_precision


def round_ste(x: torch.Tensor) -> torch.Tensor:
    """round(x) forward, identity gradient."""
    return x + (torch.round(x) - x).detach()


class FSQ(nn.Module):
    def __init__(self, levels: list[int], dim: int, eps: float = 1e-3, out_bias: float = 0.0):
        super().__init__()
        levels = [int(L) for L in levels]
        if not levels or any(L < 2 for L in levels):
            raise ValueError(f"FSQ levels must be integers >= 2, got {levels}")
        self.levels = levels
        self.dim = dim
        self.eps = eps
        d = len(levels)
        basis = [1]
        for L in levels[:-1]:
            basis.append(basis[-1] * L)
        L_t = torch.tensor(levels, dtype=torch.float32)
        half_l = (L_t - 1) * (1 - eps) / 2
        offset = torch.where(torch.tensor(levels) % 2 == 0, 0.5, 0.0)
        self.register_buffer("_levels", torch.tensor(levels, dtype=torch.int64), persistent=False)
        self.register_buffer("_basis", torch.tensor(basis, dtype=torch.int64), persistent=False)
        half_width = torch.tensor([L // 2 for L in levels], dtype=torch.float32)
        self.register_buffer("_half_width", half_width, persistent=False)
        self.register_buffer("_half_l", half_l, persistent=False)
        self.register_buffer("_offset", offset, persistent=False)
        self.register_buffer("_shift", torch.atanh(offset / half_l), persistent=False)
        self.project_in = nn.Linear(dim, d)
        self.project_out = nn.Linear(d, dim)
        nn.init.constant_(self.project_out.bias, out_bias)

    @property
    def codebook_size(self) -> int:
        return math.prod(self.levels)

    @property
    def basis(self) -> list[int]:
        return self._basis.tolist()

    def bound(self, z: torch.Tensor) -> torch.Tensor:
        """(..., d) -> (..., d), dim i in (-(L_i-1)/2 - offset_i, (L_i-1)/2 - offset_i)."""
        return torch.tanh(z + self._shift) * self._half_l - self._offset

    def quantize(self, z: torch.Tensor) -> torch.Tensor:
        """(..., d) pre-quantization values -> codes (..., d) in [-1, 1], straight-through gradient."""
        return round_ste(self.bound(z)) / self._half_width

    def codes_to_indices(self, codes: torch.Tensor) -> torch.Tensor:
        """codes (..., d) -> indices (...,) int64 in [0, codebook_size) (dimension 0 least significant)."""
        digits = torch.round(codes * self._half_width + self._half_width).long()
        return (digits * self._basis).sum(dim=-1)

    def indices_to_codes(self, indices: torch.Tensor) -> torch.Tensor:
        """indices (...,) int -> codes (..., d) float."""
        digits = torch.div(indices.long()[..., None], self._basis, rounding_mode="floor") % self._levels
        return (digits.to(self._half_width.dtype) - self._half_width) / self._half_width

    def decode_indices(self, indices: torch.Tensor) -> torch.Tensor:
        """Token indices (...,) -> quantized features (..., dim) (what forward returns as z_q)."""
        return self.project_out(self.indices_to_codes(indices).to(self.project_out.weight.dtype))

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z (..., dim) -> z_q (..., dim), indices (...,) int64.

        project_in and the rounding run in float32 under autocast too (a dim x d Linear: cheap), so training
        under bf16 picks the same codes export picks in float32; project_out follows the autocast state."""
        with float32_geometry(z.device):
            codes = self.quantize(self.project_in(full_precision(z)))
        return self.project_out(codes), self.codes_to_indices(codes.detach())

    def describe(self) -> dict:
        """What a token file needs to decode indices again (stored with exported tokens)."""
        return {
            "type": "fsq",
            "levels": list(self.levels),
            "codebook_size": self.codebook_size,
            "basis": self.basis,
            "basis_order": "index = sum_i digit_i * basis_i, basis_i = prod_{j<i} levels_j: "
                           "dimension 0 least significant",
            "digit": "digit_i = round(code_i * (L_i // 2) + L_i // 2) in [0, L_i); "
                     "code_i = (digit_i - L_i // 2) / (L_i // 2)",
            "bound": f"tanh(z + atanh(offset / half_l)) * half_l - offset, half_l = (L - 1)(1 - {self.eps}) / 2, "
                     "offset = 0.5 for even L else 0",
            "dim": self.dim,
            "project_in": {"weight": list(self.project_in.weight.shape), "bias": list(self.project_in.bias.shape)},
            "project_out": {"weight": list(self.project_out.weight.shape), "bias": list(self.project_out.bias.shape)},
        }
