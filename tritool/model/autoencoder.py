"""The triplane autoencoder: images -> ImageEnc -> lifting -> (FSQ) -> triplane -> renderer (paper §3).

encode(images (B, N, 3, H, W), K (B, N, 3, 3), T_ego_cam (B, N, 4, 4)) -> Triplane
render(planes, origins (B, R, 3), dirs (B, R, 3)) -> dict(rgb (B, R, 3), depth (B, R), opacity (B, R))
forward(...) = render(encode(...), ...)

Rays are in the ego frame (tritool.geometry.camera.pixel_rays: dirs with unit camera z). K must be for
the H x W of the images passed in (rescale with tritool.geometry.camera.resize_intrinsics).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn as nn

from tritool.geometry.grid import GridSpec
from tritool.model.encoders import build_encoder
from tritool.model.lifting import TriplaneLifting
from tritool.model.presets import ModelConfig
from tritool.model.triplane import Triplane


class TriplaneCodes(NamedTuple):
    """FSQ indices per plane cell: xy (B, Sx, Sy), xz (B, Sx, Sz), yz (B, Sy, Sz), int64."""

    xy: torch.Tensor
    xz: torch.Tensor
    yz: torch.Tensor


class TriplaneAutoencoder(nn.Module):
    """ModelConfig -> encoder + lifting (+ FSQ) + renderer.

    with_renderer=False builds the tokenizer half only (encode works, render does not); benchmarks and
    token export use it to skip the decoder.
    """

    def __init__(self, cfg: ModelConfig, with_renderer: bool = True):
        super().__init__()
        self.cfg = cfg
        self._grid = cfg.grid_spec()
        self.encoder = build_encoder(cfg.encoder)
        self.lifting = TriplaneLifting(cfg.lifting, self._grid, in_channels=self.encoder.out_channels,
                                       feat_dim=cfg.feat_dim)
        self.fsq = None
        if cfg.fsq_levels:
            from tritool.model.fsq import FSQ

            # project_out starts at the continuous planes' mean (the lifting's output bias): see fsq.py
            self.fsq = FSQ(list(cfg.fsq_levels), cfg.feat_dim, out_bias=cfg.lifting.out_bias)
        self.renderer = None
        if with_renderer:
            # Imported here so the tokenizer half does not depend on the renderer package.
            from tritool.model.render import Renderer

            self.renderer = Renderer(cfg.render, self._grid, cfg.feat_dim)

    @property
    def grid_spec(self) -> GridSpec:
        return self._grid

    def image_features(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, N, 3, H, W) in [0, 1] -> ImageEnc features (B, N, C, Hf, Wf)."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, N, 3, H, W), got {tuple(images.shape)}")
        B, N = images.shape[:2]
        f = self.encoder(images.flatten(0, 1))
        return f.view(B, N, *f.shape[1:])

    def encode_continuous(self, images: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor,
                          features: torch.Tensor | None = None) -> Triplane:
        """The triplane before any quantisation (features: image_features(images) when already computed)."""
        feats = self.image_features(images) if features is None else features
        return self.lifting(feats, K, T_ego_cam, image_hw=tuple(images.shape[-2:]))

    def encode_with_codes(self, images: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor,
                          features: torch.Tensor | None = None) -> tuple[Triplane, TriplaneCodes | None]:
        """(Triplane, codes): with FSQ each plane cell's feature vector is quantised (straight-through)
        and its index returned; without FSQ codes is None."""
        planes = self.encode_continuous(images, K, T_ego_cam, features)
        if self.fsq is None:
            return planes, None
        q_planes, codes = [], []
        for p in planes:  # (B, D, Si, Sj): FSQ acts on the channel vector of each cell
            z_q, idx = self.fsq(p.permute(0, 2, 3, 1))
            q_planes.append(z_q.permute(0, 3, 1, 2))
            codes.append(idx)
        return Triplane(*q_planes), TriplaneCodes(*codes)

    def encode(self, images: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor) -> Triplane:
        """images (B, N, 3, H, W) in [0, 1], K (B, N, 3, 3) for H x W, T_ego_cam (B, N, 4, 4) -> Triplane
        (quantised when cfg.fsq_levels is set)."""
        return self.encode_with_codes(images, K, T_ego_cam)[0]

    def render(self, planes: Triplane, origins: torch.Tensor, dirs: torch.Tensor) -> dict[str, torch.Tensor]:
        """origins, dirs (B, R, 3) ego frame -> dict(rgb (B, R, 3), depth (B, R), opacity (B, R))."""
        if self.renderer is None:
            raise RuntimeError("this TriplaneAutoencoder was built with with_renderer=False")
        return self.renderer(planes, origins, dirs)

    def forward(self, images, K, T_ego_cam, origins, dirs) -> dict[str, torch.Tensor]:
        return self.render(self.encode(images, K, T_ego_cam), origins, dirs)


def parameter_counts(model_or_cfg) -> dict[str, int]:
    """Parameter counts per part of a TriplaneAutoencoder (or of the one a ModelConfig builds):
    encoder, lifting, renderer (decoder + background), fsq, total. A part the model lacks counts 0."""
    model = TriplaneAutoencoder(model_or_cfg) if isinstance(model_or_cfg, ModelConfig) else model_or_cfg
    counts: dict[str, int] = {}
    for part in ("encoder", "lifting", "renderer", "fsq"):
        m = getattr(model, part, None)
        counts[part] = 0 if m is None else sum(p.numel() for p in m.parameters())
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts
