"""The memory bound of an eval-recon request, checked before anything is allocated: the arrays evaluate()
holds at its peak, summed from a table of bytes per pixel, refused above physical memory (and images
OpenCV cannot hold). The table was checked against one measured peak (docs/decisions.md "eval-recon's
memory bound")."""

from __future__ import annotations

import os

from tritool.errors import TritoolError

# What evaluate() allocates per pixel of a render resolution (float32 4 B, float64 8 B), for the bound
# check_eval_memory puts on a request before any of it is allocated:
# per camera of a set, all at once: its rays (pixel grid 8, origins 12, directions 12), the rendered RGB,
# depth and opacity (20) and their concatenation over chunks (20), the clamped RGB (12);
BYTES_PER_CAMERA_PIXEL = 8 + 12 + 12 + 20 + 20 + 12
# per image scored, one at a time: ground truth and prediction as float64 (48), the equal-budget baseline
# (float32 copy, upsample and clip: 36), SSIM's float64 working set (skimage, ~12 maps of one channel: 96);
BYTES_PER_SCORED_PIXEL = 48 + 36 + 96
# per camera of every frame in the loader's hands (the item scored and those decoded ahead): RGB float32;
BYTES_PER_LOADED_PIXEL = 12
# with --report, per camera of every frame, set and resolution: ground truth, prediction and depth kept.
BYTES_PER_REPORT_PIXEL = 12 + 12 + 4
LOADER_PREFETCH = 4  # items each DataLoader worker decodes ahead (FrameLoader's prefetch)
CV_MAX_VALUES = 2**31 - 1  # OpenCV's Mat: H*W*channels must fit an int


def physical_memory_bytes() -> int | None:
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def eval_memory_bytes(resolutions, enc_hw, cam_sets, n_cams: int, frames: int, workers: int,
                      report: bool) -> int:
    """Bytes evaluate() holds at its peak for this request (the BYTES_PER_* table above): the loader's frames
    at every size, the largest camera set rendered and scored at the largest resolution, and the report's
    pictures of every frame."""
    sizes = [tuple(enc_hw)] + [tuple(hw) for hw in resolutions if tuple(hw) != tuple(enc_hw)]
    loaded = sum(h * w for h, w in sizes) * n_cams * BYTES_PER_LOADED_PIXEL * (1 + workers * LOADER_PREFETCH)
    widest = max(len(cams) for _, cams in cam_sets)
    render = max(h * w for h, w in resolutions) * (widest * BYTES_PER_CAMERA_PIXEL + BYTES_PER_SCORED_PIXEL)
    pictures = (frames * sum(len(cams) for _, cams in cam_sets) * sum(h * w for h, w in resolutions)
                * BYTES_PER_REPORT_PIXEL) if report else 0
    return loaded + render + pictures


def check_eval_memory(resolutions, enc_hw, cam_sets, n_cams: int, frames: int, workers: int, report: bool,
                      limit: int | None = None) -> None:
    """Refuse, in one line with the size it would need, a request whose arrays cannot fit this machine's
    memory (`limit`, default: physical memory) or an image OpenCV cannot hold, before anything is allocated
    (else a huge request fails deep inside OpenCV or the allocator with a traceback, not one line)."""
    limit = physical_memory_bytes() if limit is None else limit
    need = eval_memory_bytes(resolutions, enc_hw, cam_sets, n_cams, frames, workers, report)
    if limit is not None and need > limit:
        H, W = max(resolutions, key=lambda hw: hw[0] * hw[1])
        widest = max(len(cams) for _, cams in cam_sets)
        raise TritoolError(f"--resolution {H}x{W} with {widest} camera(s) would need about {need / 1e9:,.1f} GB for "
                           f"the arrays eval-recon holds ({H * W:,} pixels x cameras x bytes per pixel"
                           f"{', report pictures of every frame' if report else ''}), more than this machine's "
                           f"{limit / 1e9:,.1f} GB of memory; choose a smaller --resolution, fewer --cams, --limit "
                           "or no --report")
    for H, W in resolutions:
        if H * W * 3 > CV_MAX_VALUES:
            raise TritoolError(f"--resolution {H}x{W}: {H * W * 3:,} values per RGB image, more than OpenCV's "
                               f"limit of {CV_MAX_VALUES:,}")
