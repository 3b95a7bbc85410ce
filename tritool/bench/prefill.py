"""The paper's inference-time scaling study (its Fig. 4): tokenizer time + prefill time of an
autoregressive LLaMA-style decoder, for camera counts x context frames, triplane tokens vs the
160-tokens-per-image patch baseline, measured in the same process. The same decoder (with a key/value cache
for incremental decoding) is the policy of `tritool bench policy` (tritool/bench/policy.py).

Token counts come from `tritool.tokens.budget.token_budget` (the numbers `tritool tokens-info` prints).
The decoder has random weights: prefill cost depends on sequence length and width, not on the weights.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from tritool.bench.harness import machine, time_median
from tritool.tokens.budget import PATCH_BASELINE_PER_IMAGE, token_budget


@dataclass
class DecoderSize:
    dim: int
    layers: int
    heads: int
    ffn: int


# LLaMA-family widths for the paper's 1B / 3B / 7B backbones (GPU only), and CPU-sized stand-ins.
SIZES = {
    "tiny": DecoderSize(256, 4, 4, 688),
    "small": DecoderSize(512, 8, 8, 1376),
    "1b": DecoderSize(2048, 16, 32, 8192),
    "3b": DecoderSize(3072, 28, 24, 8192),
    "7b": DecoderSize(4096, 32, 32, 11008),
}


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def rotary(x: torch.Tensor, base: float = 10000.0, offset: int = 0) -> torch.Tensor:
    """Rotary position embedding on (B, H, L, Dh) for positions offset .. offset + L - 1."""
    B, H, L, Dh = x.shape
    half = Dh // 2
    freqs = base ** (-torch.arange(half, device=x.device, dtype=torch.float32) / half)
    ang = torch.arange(offset, offset + L, device=x.device, dtype=torch.float32)[:, None] * freqs[None]
    cos, sin = ang.cos().to(x.dtype), ang.sin().to(x.dtype)
    x1, x2 = x[..., :half], x[..., half:]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


class Block(nn.Module):
    """Pre-norm attention + SwiGLU. causal=False makes it an encoder block (all tokens see each other)."""

    def __init__(self, s: DecoderSize, causal: bool = True):
        super().__init__()
        self.heads = s.heads
        self.causal = causal
        self.n1, self.n2 = RMSNorm(s.dim), RMSNorm(s.dim)
        self.qkv = nn.Linear(s.dim, 3 * s.dim, bias=False)
        self.o = nn.Linear(s.dim, s.dim, bias=False)
        self.gate = nn.Linear(s.dim, s.ffn, bias=False)
        self.up = nn.Linear(s.dim, s.ffn, bias=False)
        self.down = nn.Linear(s.ffn, s.dim, bias=False)

    def forward(self, x, cache: dict | None = None):
        """x (B, L, D). cache: None, or a dict this block fills with its keys / values ("k", "v": (B, H, T, Dh)) and
        extends on later calls (incremental decoding: new tokens sit at positions T.. and see everything before)."""
        B, L, D = x.shape
        q, k, v = self.qkv(self.n1(x)).view(B, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        start = cache["k"].shape[2] if cache is not None and "k" in cache else 0
        q, k = rotary(q, offset=start), rotary(k, offset=start)
        if start:
            k = torch.cat([cache["k"], k], dim=2)
            v = torch.cat([cache["v"], v], dim=2)
        if cache is not None:
            cache["k"], cache["v"] = k, v
        if not self.causal or (start and L == 1):
            a = F.scaled_dot_product_attention(q, k, v)
        elif start:  # several new tokens after a cache: causal among themselves, all of the cache before them
            mask = torch.ones(L, start + L, dtype=torch.bool, device=x.device).tril(start)
            a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        else:
            a = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        x = x + self.o(a.transpose(1, 2).reshape(B, L, D))
        h = self.n2(x)
        return x + self.down(F.silu(self.gate(h)) * self.up(h))


class Decoder(nn.Module):
    """LLaMA-style stack (RMSNorm, rotary, SwiGLU, causal SDPA) fed token embeddings directly."""

    def __init__(self, s: DecoderSize, causal: bool = True):
        super().__init__()
        self.blocks = nn.ModuleList(Block(s, causal) for _ in range(s.layers))
        self.norm = RMSNorm(s.dim)

    def forward(self, x, caches: list[dict] | None = None):
        """x (B, L, D) -> (B, L, D). caches: one dict per block for incremental decoding (see Block)."""
        for i, b in enumerate(self.blocks):
            x = b(x, None if caches is None else caches[i])
        return self.norm(x)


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
            t_base = time_median(lambda: _baseline_tokens(model, images), cfg.repeats, cfg.warmup, sync)["median_s"]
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


def _baseline_tokens(model, images):
    f = model.encoder(images.flatten(0, 1))
    side = int(math.sqrt(PATCH_BASELINE_PER_IMAGE * f.shape[-1] / f.shape[-2]))
    return F.adaptive_avg_pool2d(f, (PATCH_BASELINE_PER_IMAGE // side, side))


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
