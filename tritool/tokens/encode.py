"""Frames -> tokens: the one encode path. `tritool export-tokens` writes what `token_arrays` returns, and
`tritool bench policy` reads its triplane variants through the same function (byte-equal tokens), its patch
and Flex variants through `patch_tokens` beside it.

    encode_frames(model, images (B, N, 3, H, W), K (B, N, 3, 3), T_ego_cam (B, N, 4, 4))
        -> FrameEncoding(features (B, N, C, Hf, Wf), planes Triplane, codes TriplaneCodes | None)
    token_arrays(planes, codes, layout, mode, dtype) -> {plane: numpy (B, L_p, F_p)}   (what a token row holds)
    patch_tokens(features (B, N, C, Hf, Wf), per_image=160) -> (B, N * per_image, C)  (the patch baseline)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from tritool.model.triplane import Triplane
from tritool.model.triplane import PLANES
from tritool.tokens.budget import PATCH_BASELINE_PER_IMAGE
from tritool.tokens.patchify import TokenLayout, patchify_plane, patchify_triplane

VALUE_DTYPES = {"float16": np.float16, "float32": np.float32}


class FrameEncoding(NamedTuple):
    features: torch.Tensor  # (B, N, C, Hf, Wf) image encoder output
    planes: Triplane  # (quantised with FSQ)
    codes: object  # TriplaneCodes or None


@torch.no_grad()
def encode_frames(model, images: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor) -> FrameEncoding:
    """One pass of the tokenizer (image encoder, lifting, FSQ when the model has it) over a batch of frames."""
    features = model.image_features(images)
    planes, codes = model.encode_with_codes(images, K, T_ego_cam, features=features)
    return FrameEncoding(features, planes, codes)


def token_arrays(planes: Triplane, codes, layout: TokenLayout, mode: str = "continuous",
                 dtype: str = "float16") -> dict[str, np.ndarray]:
    """The token values of every plane in layout order: continuous (B, L_p, F_p) in `dtype` (patchified
    planes, cast after patchifying, so the bytes do not depend on the planes' dtype when that is `dtype`
    already), discrete (B, L_p, p_i * p_j) int32 FSQ indices."""
    if mode == "continuous":
        toks = patchify_triplane(planes, layout)
        return {p: toks[p].detach().cpu().numpy().astype(VALUE_DTYPES[dtype]) for p in PLANES}
    if codes is None:
        raise ValueError("discrete tokens need FSQ codes")
    out = {}
    for p, c in zip(PLANES, codes):
        row0, rows, _, pi, pj = layout.plane(p)
        idx = patchify_plane(c[:, None].float(), pi, pj, row0, rows)  # (B, L, pi*pj), exact small ints
        out[p] = idx.to(torch.int32).cpu().numpy()
    return out


def patch_grid(n_tokens: int, hf: int, wf: int) -> tuple[int, int]:
    """(rows, cols) with rows * cols = n_tokens whose aspect is closest to the feature map's (160 on 16x24 -> 10x16)."""
    pairs = [(r, n_tokens // r) for r in range(1, n_tokens + 1) if n_tokens % r == 0]
    return min(pairs, key=lambda p: abs(math.log(p[0] / p[1]) - math.log(hf / wf)))


def patch_tokens(features: torch.Tensor, per_image: int = PATCH_BASELINE_PER_IMAGE) -> torch.Tensor:
    """Encoder features (B, N, C, Hf, Wf) -> (B, N * per_image, C): each map average-pooled to per_image cells
    (rows x cols from patch_grid), camera-major, row-major within an image (the paper's 160-per-image shape)."""
    B, N, C, hf, wf = features.shape
    r, c = patch_grid(per_image, hf, wf)
    pooled = F.adaptive_avg_pool2d(features.flatten(0, 1), (r, c))  # (B N, C, r, c)
    return pooled.flatten(2).transpose(1, 2).reshape(B, N * r * c, C)
