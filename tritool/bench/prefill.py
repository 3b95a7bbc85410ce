"""The paper's inference-time scaling study (its Fig. 4): tokenizer time + prefill time of an
autoregressive LLaMA-style decoder, for camera counts x context frames, triplane tokens vs the
160-tokens-per-image patch baseline, measured in the same process. The decoder is the policies' own
(`tritool.policy.decoder`, the decoder of `tritool bench policy`).

Token counts come from `tritool.tokens.budget.token_budget` (the numbers `tritool tokens-info` prints).
The decoder has random weights: prefill cost depends on sequence length and width, not on the weights.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch

from tritool.bench.harness import machine, time_median
from tritool.policy.decoder import SIZES, Decoder
from tritool.tokens.budget import PATCH_BASELINE_PER_IMAGE, token_budget
from tritool.tokens.encode import patch_tokens


@dataclass
class PrefillConfig:
    cams: list[int] = field(default_factory=lambda: [4, 7])
    frames: list[int] = field(default_factory=lambda: [1, 2, 4, 6])
    size: str = "tiny"
    preset: str = "cpu-small"  # tokenizer model preset
    grid: tuple[int, int, int] = (96, 96, 48)  # token counts: the paper's grid
    patches: list[tuple[int, int, int]] = field(default_factory=lambda: [(8, 8, 8), (4, 6, 6)])
    image_hw: tuple[int, int] | None = None  # tokenizer input size (default: the preset's)
    repeats: int = 5
    warmup: int = 1
    device: str = "cpu"


def token_counts(cams: int, frames: int, grid, patch) -> dict:
    """Sequence lengths: triplane (halfplane when all cameras face front, i.e. the 4-camera setup) vs patches."""
    halfplane = cams == 4
    per_step = token_budget(grid, patch, halfplane=halfplane, cams=cams)["per_timestep"]
    return {"triplane": per_step * frames, "baseline": PATCH_BASELINE_PER_IMAGE * cams * frames, "halfplane": halfplane}


def run_prefill(cfg: PrefillConfig) -> dict:
    from tritool.model.autoencoder import TriplaneAutoencoder
    from tritool.model.presets import get_preset
    dev = torch.device(cfg.device)
    sync = dev.type == "cuda"
    dtype = torch.bfloat16 if sync else torch.float32
    size = SIZES[cfg.size]
    decoder = Decoder(size).to(dev, dtype).eval()
    mcfg = get_preset(cfg.preset)
    model = TriplaneAutoencoder(mcfg, with_renderer=False).to(dev).eval()
    H, W = cfg.image_hw or tuple(mcfg.image_hw)
    results = []
    for cams in cfg.cams:
        images = torch.rand(1, cams, 3, H, W, device=dev)
        K = torch.tensor([[W / 2, 0, (W - 1) / 2], [0, W / 2, (H - 1) / 2], [0, 0, 1.0]], device=dev).expand(1, cams, 3, 3)
        T = _ring_rig(cams, dev)
        with torch.no_grad():
            # Tokenizers per timestep (one camera set -> one triplane; the baseline encodes each image and
            # pools its feature map to 160 tokens, like the paper's patch tokenizers).
            t_tri = time_median(lambda: model.encode(images, K, T), cfg.repeats, cfg.warmup, sync)["median_s"]
            t_base = time_median(lambda: patch_tokens(model.image_features(images)), cfg.repeats, cfg.warmup, sync)["median_s"]
        for frames in cfg.frames:
            for patch in cfg.patches:
                n = token_counts(cams, frames, cfg.grid, patch)
                seq = {}
                for kind in ("triplane", "baseline"):
                    x = torch.randn(1, n[kind], size.dim, device=dev, dtype=dtype)
                    with torch.no_grad():
                        seq[kind] = time_median(lambda: decoder(x), cfg.repeats, cfg.warmup, sync)["median_s"]
                tok = frames * _projection_time(mcfg.feat_dim, size.dim, cfg.grid, patch, n["halfplane"], dev, cfg, sync)
                tri_total = frames * t_tri + tok + seq["triplane"]
                base_total = frames * t_base + seq["baseline"]
                results.append({
                    "cams": cams, "frames": frames, "patch": list(patch), "halfplane": n["halfplane"],
                    "tokens": {"triplane": n["triplane"], "baseline": n["baseline"]},
                    "tokenizer_s": {"triplane": frames * t_tri + tok, "baseline": frames * t_base},
                    "tokenizer_note": "encoder(+lifting) per timestep at the preset's size, times frames; triplane adds "
                                      "patchify + linear on a grid-sized triplane",
                    "prefill_s": seq,
                    "total_s": {"triplane": tri_total, "baseline": base_total},
                    "prefill_ratio": seq["triplane"] / seq["baseline"],
                    "total_ratio": tri_total / base_total,
                })
    return {"benchmark": "prefill", "config": {**asdict(cfg), "decoder": asdict(size)}, "machine": machine(),
            "baseline": f"{PATCH_BASELINE_PER_IMAGE} patch tokens per image, same decoder, same process",
            "results": results}


def _ring_rig(cams: int, dev) -> torch.Tensor:
    """(1, cams, 4, 4) T_ego_cam: OpenCV cameras 1.5 m up, yawed around the ego (front-facing first)."""
    yaws = [0.0, 0.0, 0.9, -0.9, math.pi, 2.2, -2.2]
    yaws = yaws[:cams] if cams <= len(yaws) else [2 * math.pi * i / cams for i in range(cams)]
    Ts = []
    for yaw in yaws:
        c, s = math.cos(yaw), math.sin(yaw)
        T = torch.eye(4)
        # columns: camera x (right) = (s, -c, 0), y (down) = (0, 0, -1), z (optical axis) = (c, s, 0)
        T[:3, :3] = torch.tensor([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
        T[2, 3] = 1.5
        Ts.append(T)
    return torch.stack(Ts)[None].to(dev)


def _projection_time(feat_dim, d_ar, grid, patch, halfplane, dev, cfg, sync) -> float:
    """Patchify + one linear layer per plane into D_AR, on a triplane of the token-count grid."""
    from tritool.model.triplane import Triplane
    from tritool.tokens.patchify import TokenLayout, TriplaneTokenizer

    sx, sy, sz = grid
    planes = Triplane(torch.randn(1, feat_dim, sx, sy, device=dev), torch.randn(1, feat_dim, sx, sz, device=dev),
                      torch.randn(1, feat_dim, sy, sz, device=dev))
    tok = TriplaneTokenizer(TokenLayout(tuple(grid), tuple(patch), halfplane, feat_dim), d_ar).to(dev)
    with torch.no_grad():
        return time_median(lambda: tok(planes), cfg.repeats, cfg.warmup, sync)["median_s"]


def bar_chart(result: dict, path) -> None:
    """PNG like the paper's Fig. 4: total time per (cams, frames), triplane patch sizes vs baseline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rs = result["results"]
    groups = sorted({(r["cams"], r["frames"]) for r in rs})
    patches = sorted({tuple(r["patch"]) for r in rs})
    fig, ax = plt.subplots(figsize=(max(6, len(groups) * 1.2), 3.6))
    width = 0.8 / (len(patches) + 1)
    for gi, (c, f) in enumerate(groups):
        base = next(r for r in rs if r["cams"] == c and r["frames"] == f)
        ax.bar(gi, base["total_s"]["baseline"] * 1e3, width, color="#999999", label="patch baseline (160/img)" if gi == 0 else None)
        for pi, p in enumerate(patches):
            r = next(r for r in rs if r["cams"] == c and r["frames"] == f and tuple(r["patch"]) == p)
            ax.bar(gi + (pi + 1) * width, r["total_s"]["triplane"] * 1e3, width,
                   label=f"triplane {'-'.join(map(str, p))}" if gi == 0 else None)
    ax.set_xticks([i + width * len(patches) / 2 for i in range(len(groups))], [f"{c} cams\n{f} frames" for c, f in groups])
    ax.set_ylabel("tokenizer + prefill (ms)")
    ax.set_title(f"decoder {result['config']['size']} on {result['machine'].get('gpu', 'CPU')}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
