"""Camera rays and pixel selection for training (SPEC §1, §4): fit's sampler is `select_rays`.

Pixel coordinates are (u, v) = (column, row) with pixel centres at integers, as in
tritool.geometry.camera. Ray directions come from `pixel_rays`: d = R_ego_cam K^-1 [u, v, 1], which has
unit camera-frame z, so the ray parameter t equals camera depth in metres.
"""

from __future__ import annotations

import torch

from tritool.errors import TritoolError
from tritool.geometry.camera import pixel_rays
from tritool.model.precision import float32_geometry, full_precision


def camera_rays(K: torch.Tensor, T_ego_cam: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego-frame rays through pixels, one camera per leading index.

    K (..., 3, 3), T_ego_cam (..., 4, 4), uv (..., R, 2) -> origins (..., R, 3), dirs (..., R, 3) (unit camera z).
    E.g. K (B, 3, 3) with uv (B, R, 2), or K (B, N, 3, 3) with uv (B, N, R, 2).
    At least float32, autocast or not (uv up to 511 is not representable in bf16).
    """
    uv = full_precision(uv)
    K = K.to(uv.dtype)[..., None, :, :]
    T = T_ego_cam.to(uv.dtype)[..., None, :, :]
    with float32_geometry(uv.device):
        return pixel_rays(K, T, uv)


def image_pixels(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """All pixel centres of an image, row-major (row v, then column u): (H*W, 2) as (u, v)."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype), torch.arange(width, device=device, dtype=dtype), indexing="ij"
    )
    return torch.stack([u, v], dim=-1).reshape(-1, 2)


def sample_random_pixels(height: int, width: int, n: int, generator: torch.Generator | None = None,
                         device=None) -> torch.Tensor:
    """n distinct uniformly random pixel centres (u, v) of one image, float (n, 2). n may not exceed H*W.
    Not fit's draw (select_rays draws with replacement over every camera's pixels): the renderer's benchmark
    and tests use it for rays without repeats."""
    if n > height * width:
        raise ValueError(f"cannot draw {n} distinct pixels from a {height}x{width} image")
    flat = torch.randperm(height * width, generator=generator, device=device)[:n]
    return torch.stack([flat % width, flat // width], dim=-1).to(torch.float32)


def sample_patches(height: int, width: int, patch: int, n: int, stride: int = 1,
                   generator: torch.Generator | None = None, device=None) -> torch.Tensor:
    """n square patches of patch x patch pixel centres, float (n, patch, patch, 2) as (u, v), rows first.

    `stride` > 1 spreads the patch over stride*(patch-1)+1 pixels (more context for LPIPS at the same ray
    count). Top-left corners are uniform over the positions that keep the patch inside the image.
    """
    span = stride * (patch - 1) + 1
    if span > height or span > width:
        raise ValueError(f"a {patch}x{patch} patch with stride {stride} does not fit a {height}x{width} image")
    u0 = torch.randint(0, width - span + 1, (n,), generator=generator, device=device)
    v0 = torch.randint(0, height - span + 1, (n,), generator=generator, device=device)
    offs = torch.arange(patch, device=device) * stride
    u = u0[:, None, None] + offs[None, None, :]  # columns vary along the last patch axis
    v = v0[:, None, None] + offs[None, :, None]
    return torch.stack(torch.broadcast_tensors(u, v), dim=-1).to(torch.float32)


def gather_pixels(images: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Values at integer pixel centres: images (B, C, H, W), uv (B, R, 2) -> (B, R, C). No interpolation."""
    B, C, H, W = images.shape
    idx = uv[..., 1].long() * W + uv[..., 0].long()  # (B, R)
    flat = images.reshape(B, C, H * W)
    return torch.gather(flat, 2, idx[:, None, :].expand(B, C, idx.shape[1])).transpose(1, 2)


def select_rays(batch: dict, n_rays: int, n_patches: int, patch: int, stride: int, g: torch.Generator):
    """fit's rays: random rays (L1) and square patches (LPIPS) over all cameras of a batch of frames.

    batch: images (B, N, 3, H, W), K (B, N, 3, 3), T_ego_cam (B, N, 4, 4), optional depth (B, N, H, W).
    Random rays are uniform over (camera, pixel), with replacement; each patch is one camera's
    (sample_patches, corners uniform over the positions that keep it inside the image). Draws come from `g`
    in a fixed order (rays' cameras, columns, rows; patches' cameras, then corners): resumed runs replay them.
    Returns origins/dirs (B, R, 3), target rgb (B, R, 3), target depth (B, R) or None, and the number of
    leading rays that are random (the rest are n_patches * patch^2 patch pixels, patch-major, rows first).
    """
    images, K, T = batch["images"], batch["K"], batch["T_ego_cam"]
    B, N, _, H, W = images.shape
    depth = batch.get("depth")
    c = torch.randint(0, N, (B, n_rays), generator=g)
    u = torch.randint(0, W, (B, n_rays), generator=g)
    v = torch.randint(0, H, (B, n_rays), generator=g)
    cam_idx, uv = [c], [torch.stack([u, v], -1)]
    if n_patches:
        span = stride * (patch - 1) + 1
        if span > H or span > W:
            raise TritoolError(f"LPIPS patch {patch}x{patch} (stride {stride}) does not fit {H}x{W} images; "
                               "lower train.patch_size")
        pc = torch.randint(0, N, (B, n_patches), generator=g)
        pixels = sample_patches(H, W, patch, B * n_patches, stride, generator=g).long()  # (B*n_patches, P, P, 2)
        cam_idx.append(pc[..., None, None].expand(B, n_patches, patch, patch).reshape(B, -1))
        uv.append(pixels.reshape(B, -1, 2))
    cam_idx = torch.cat(cam_idx, 1)  # (B, R)
    uv = torch.cat(uv, 1)  # (B, R, 2) long
    bi = torch.arange(B)[:, None].expand_as(cam_idx)
    target = images[bi, cam_idx, :, uv[..., 1], uv[..., 0]]  # (B, R, 3)
    target_depth = depth[bi, cam_idx, uv[..., 1], uv[..., 0]] if depth is not None else None
    origins, dirs = camera_rays(K[bi, cam_idx], T[bi, cam_idx], uv.float()[..., None, :])
    return origins[..., 0, :], dirs[..., 0, :], target, target_depth, n_rays
