"""ImageEnc backends behind one interface (SPEC §3.1, paper eq. 1).

Every encoder maps images (B*N, 3, H, W) with RGB in [0, 1] to features (B*N, C, Hf, Wf) whose map
spans the whole image, so a pixel (u, v) reads the feature at normalised grid_sample coordinates
((u + 0.5) / W * 2 - 1, (v + 0.5) / H * 2 - 1) whatever the stride (lifting relies on this). ImageNet
normalisation happens inside the encoder so callers never pre-normalise.

Backends:
- `SmallCNN`: from scratch, stride 1, 2, 4 or 8, GroupNorm (batch-size independent: B*N can be 4 images).
- `ResNetEncoder`: torchvision resnet18/resnet50 truncated after layer1..layer4, 1x1 projection to D_f.
- `DinoV2Encoder`: timm ViT-S/14 (the DINOv2-small architecture), patch tokens reshaped to a map.

Pretrained weights (SPEC §7, no hub is reachable): `weights=None` trains from scratch; a path loads a
local state dict; "cache" loads the file the torch hub cache would hold. Nothing is downloaded unless
`allow_download=True`. A missing file raises TritoolError naming the path that was looked for.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from tritool.errors import TritoolError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Official checkpoints; their basenames are what torch.hub.load_state_dict_from_url caches under
# <torch hub dir>/checkpoints/, which is where weights="cache" looks.
RESNET_URLS = {
    "resnet18": "https://download.pytorch.org/models/resnet18-f37072fd.pth",
    "resnet50": "https://download.pytorch.org/models/resnet50-11ad3fa6.pth",
}
DINOV2_SMALL_URL = "https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth"
DINOV2_SMALL_TIMM_NAME = "vit_small_patch14_dinov2"
DINOV2_SMALL_HF_REPO = "timm/vit_small_patch14_dinov2.lvd142m"


class ImageEncoder(nn.Module):
    """Interface: forward(images (B*N, 3, H, W) in [0, 1]) -> features (B*N, out_channels, Hf, Wf).

    `stride` is the nominal pixels per feature cell (Hf ~= H / stride); the feature map always spans
    the full image extent.
    """

    out_channels: int
    stride: int

    def __init__(self):
        super().__init__()
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> ImageNet-normalised."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
        return (images - self.pixel_mean.to(images.dtype)) / self.pixel_std.to(images.dtype)


# --------------------------------------------------------------------------------------------- weights


def torch_hub_checkpoint_path(url: str) -> Path:
    """Where torch.hub.load_state_dict_from_url caches `url` (honours TORCH_HOME)."""
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(url)


def load_state_dict_file(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from a local .pth/.pt/.bin (torch.load, weights only) or .safetensors file.

    Checkpoints that wrap the weights under "state_dict" or "model" are unwrapped.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise TritoolError("pretrained weights file not found", where=path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path), device="cpu")
        else:
            sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # corrupt or foreign file: say which one
        raise TritoolError(f"cannot read pretrained weights: {e}", where=path) from e
    for key in ("state_dict", "model"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    if not isinstance(sd, dict):
        raise TritoolError("pretrained weights file does not hold a state dict", where=path)
    return sd


def resolve_weights(weights: str | None, url: str, allow_download: bool, extra_cache: list[Path] = ()) -> dict | None:
    """weights None -> None (from scratch); a path -> its state dict; "cache" -> the torch hub cache file
    for `url` (or the first existing `extra_cache` path), downloading only when allow_download."""
    if weights is None:
        return None
    if weights != "cache":
        return load_state_dict_file(weights)
    cached = torch_hub_checkpoint_path(url)
    for p in [cached, *extra_cache]:
        if p is not None and Path(p).is_file():
            return load_state_dict_file(p)
    if not allow_download:
        raise TritoolError(
            f"pretrained weights not in the torch hub cache and downloads are off (allow_download=False); "
            f"put the file from {url} there or pass a local path",
            where=cached,
        )
    return torch.hub.load_state_dict_from_url(url, map_location="cpu", progress=False)


def _load_into(module: nn.Module, sd: dict, where: str, optional_prefixes: tuple[str, ...] = ()) -> None:
    """Load sd into module; every key must match except missing ones under optional_prefixes."""
    missing, unexpected = module.load_state_dict(sd, strict=False)
    missing = [k for k in missing if not k.startswith(optional_prefixes)]
    if missing or unexpected:
        raise TritoolError(
            f"pretrained weights do not match the architecture: missing {missing[:5]}, unexpected {unexpected[:5]}",
            where=where,
        )


# --------------------------------------------------------------------------------------------- backends


class SmallCNN(ImageEncoder):
    """From-scratch CNN for CPU training: `stride` 1, 2, 4 or 8 (one stride-2 conv per factor 2; stride 1 is
    one full-resolution stage).

    rgb_skip "pool" concatenates the stride-pooled image to the features (a direct colour path from pixels
    to the triplane; a from-scratch CNN learns it only slowly); "unshuffle" concatenates the image's
    stride x stride pixel blocks as 3 * stride^2 channels (space to depth): every pixel reaches the lifting
    unchanged, where a pooled skip keeps only each block's mean. "none" (or False) adds no skip.
    """

    STRIDES = {1: 0, 2: 1, 4: 2, 8: 3}  # stride -> stride-2 stages
    SKIPS = ("none", "pool", "unshuffle")

    def __init__(self, out_channels: int = 32, stride: int = 4, width: int = 32, rgb_skip: bool | str = False):
        super().__init__()
        if stride not in self.STRIDES:
            raise ValueError(f"SmallCNN stride must be one of {sorted(self.STRIDES)}, got {stride}")
        skip = ("pool" if rgb_skip else "none") if isinstance(rgb_skip, bool) else rgb_skip
        if skip not in self.SKIPS:
            raise ValueError(f"SmallCNN rgb_skip must be true, false or one of {self.SKIPS}, got {rgb_skip!r}")
        self.rgb_skip = skip
        self.out_channels = out_channels
        self.stride = stride
        n_down = self.STRIDES[stride]
        layers: list[nn.Module] = []
        c_in = 3
        for i in range(max(n_down, 1)):
            c_out = min(width * 2**i, 4 * width)
            layers += [
                nn.Conv2d(c_in, c_out, 3, stride=2 if n_down else 1, padding=1),
                nn.GroupNorm(_groups(c_out), c_out),
                nn.GELU(),
                nn.Conv2d(c_out, c_out, 3, padding=1),
                nn.GroupNorm(_groups(c_out), c_out),
                nn.GELU(),
            ]
            c_in = c_out
        self.body = nn.Sequential(*layers)
        skip_channels = {"none": 0, "pool": 3, "unshuffle": 3 * stride * stride}[skip]
        self.proj = nn.Conv2d(c_in + skip_channels, out_channels, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.normalize(images)
        f = self.body(x)
        if self.rgb_skip == "pool":
            f = torch.cat([f, F.adaptive_avg_pool2d(x, f.shape[-2:])], dim=1)
        elif self.rgb_skip == "unshuffle":
            if x.shape[-2] % self.stride or x.shape[-1] % self.stride:
                raise ValueError(f"rgb_skip 'unshuffle' needs H and W divisible by the stride {self.stride}, "
                                 f"got {tuple(x.shape[-2:])}")
            f = torch.cat([f, F.pixel_unshuffle(x, self.stride)], dim=1)
        return self.proj(f)


def _groups(c: int) -> int:
    return next(g for g in (8, 4, 2, 1) if c % g == 0)


class ResNetEncoder(ImageEncoder):
    """torchvision resnet18/resnet50 truncated after layer`stage` (stride 4/8/16/32), 1x1 proj to out_channels."""

    STAGE_STRIDE = {1: 4, 2: 8, 3: 16, 4: 32}

    def __init__(self, arch: str = "resnet18", out_channels: int = 64, stage: int = 3,
                 weights: str | None = None, allow_download: bool = False):
        super().__init__()
        import torchvision

        if arch not in RESNET_URLS:
            raise TritoolError(f"unknown resnet arch {arch!r}; choose one of {sorted(RESNET_URLS)}")
        if stage not in self.STAGE_STRIDE:
            raise ValueError(f"resnet stage must be 1..4, got {stage}")
        net = getattr(torchvision.models, arch)(weights=None)
        sd = resolve_weights(weights, RESNET_URLS[arch], allow_download)
        if sd is not None:
            # The classifier head is dropped below; accept checkpoints with or without it.
            _load_into(net, sd, where=str(weights), optional_prefixes=("fc.",))
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.stages = nn.Sequential(*[getattr(net, f"layer{i}") for i in range(1, stage + 1)])
        c_stage = self.stages[-1][-1].conv3.out_channels if hasattr(self.stages[-1][-1], "conv3") else \
            self.stages[-1][-1].conv2.out_channels
        self.out_channels = out_channels
        self.stride = self.STAGE_STRIDE[stage]
        self.proj = nn.Conv2d(c_stage, out_channels, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.proj(self.stages(self.stem(self.normalize(images))))


class DinoV2Encoder(ImageEncoder):
    """DINOv2-small architecture (timm ViT-S/14, 22M params), patch tokens -> (B, out_channels, Hp, Wp).

    Images are resized (bilinear) to the nearest multiple of 14 per side before patchifying, so the
    patch map spans the image exactly (no padding border that would shift projected coordinates);
    timm's dynamic_img_size interpolates the position embedding to that patch grid.
    Weights: a local timm or official facebookresearch DINOv2 checkpoint (timm's filter converts it),
    or "cache": <torch hub>/checkpoints/dinov2_vits14_pretrain.pth, else the Hugging Face cache of
    timm/vit_small_patch14_dinov2.lvd142m.
    """

    patch = 14

    def __init__(self, out_channels: int = 192, weights: str | None = None, allow_download: bool = False,
                 model_name: str = DINOV2_SMALL_TIMM_NAME, checkpoint: bool = False):
        super().__init__()
        import timm

        self.vit = timm.create_model(model_name, pretrained=False, dynamic_img_size=True, num_classes=0)
        sd = resolve_weights(weights, DINOV2_SMALL_URL, allow_download, extra_cache=_hf_cache_candidates())
        if sd is not None:
            from timm.models.vision_transformer import checkpoint_filter_fn

            _load_into(self.vit, checkpoint_filter_fn(sd, self.vit), where=str(weights))
        self.out_channels = out_channels
        self.stride = self.patch
        self.proj = nn.Conv2d(self.vit.embed_dim, out_channels, 1)
        # checkpoint: timm recomputes each transformer block in backward (only with grad enabled), so
        # training keeps one block's activations instead of twelve (benchmarks/train_step.py).
        self.vit.set_grad_checkpointing(checkpoint)

    def patch_grid(self, height: int, width: int) -> tuple[int, int]:
        """(Hp, Wp) patch map for an H x W image."""
        return max(1, round(height / self.patch)), max(1, round(width / self.patch))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.normalize(images)
        hp, wp = self.patch_grid(*x.shape[-2:])
        if (hp * self.patch, wp * self.patch) != tuple(x.shape[-2:]):
            x = F.interpolate(x, size=(hp * self.patch, wp * self.patch), mode="bilinear", align_corners=False)
        tokens = self.vit.forward_features(x)  # (B, prefix + Hp*Wp, E), final norm applied
        tokens = tokens[:, self.vit.num_prefix_tokens:]
        fmap = tokens.transpose(1, 2).reshape(x.shape[0], -1, hp, wp)
        return self.proj(fmap)


def _hf_cache_candidates() -> list[Path]:
    """Files the Hugging Face hub cache may already hold for timm's DINOv2-small (no network)."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return []
    out = []
    for fname in ("model.safetensors", "pytorch_model.bin"):
        p = try_to_load_from_cache(DINOV2_SMALL_HF_REPO, fname)
        if isinstance(p, str):
            out.append(Path(p))
    return out


BACKENDS = ("small_cnn", "resnet18", "resnet50", "dinov2_small")


def build_encoder(cfg) -> ImageEncoder:
    """ImageEncoder from an EncoderConfig (tritool.model.presets)."""
    if cfg.backbone == "small_cnn":
        return SmallCNN(out_channels=cfg.out_channels, stride=cfg.stride, width=cfg.width, rgb_skip=cfg.rgb_skip)
    if cfg.backbone in ("resnet18", "resnet50"):
        return ResNetEncoder(cfg.backbone, out_channels=cfg.out_channels, stage=cfg.resnet_stage,
                             weights=cfg.weights, allow_download=cfg.allow_download)
    if cfg.backbone == "dinov2_small":
        return DinoV2Encoder(out_channels=cfg.out_channels, weights=cfg.weights, allow_download=cfg.allow_download,
                             checkpoint=cfg.checkpoint)
    raise TritoolError(f"unknown encoder backbone {cfg.backbone!r}; choose one of {list(BACKENDS)}")
