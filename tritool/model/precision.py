"""Geometry in float32 whatever the autocast state (SPEC §1).

Training runs under bf16 autocast on CUDA; evaluation and export run in float32. bf16 keeps 8 significant
bits: fx = 405.25 becomes 406 and a pixel coordinate near 500 moves in steps of 2, so projections, ray
directions, the grid mapping and sample positions computed in bf16 put training and inference at
different places in the image and the box. Everything that says *where* (projection, visibility, rays,
ego <-> grid, sample positions, bilinear taps) therefore runs inside `float32_geometry` on float32
inputs; only *what* is computed there (feature maps, MLPs, attention) runs in the autocast dtype.
"""

from __future__ import annotations

import torch


def float32_geometry(device: torch.device | str):
    """Context manager: autocast off on `device`'s type, so matmuls and friends stay in the inputs' dtype.

    Callers pass `full_precision` tensors inside: disabling autocast only stops it lowering precision.
    """
    device_type = device.type if isinstance(device, torch.device) else torch.device(device).type
    return torch.autocast(device_type=device_type, enabled=False)


def full_precision(t: torch.Tensor) -> torch.Tensor:
    """t as float32 when it is a lower-precision float (bf16, fp16); float32/float64 tensors unchanged
    (tests run geometry in double)."""
    return t.float() if t.is_floating_point() and t.dtype not in (torch.float32, torch.float64) else t
