"""The LLaMA-style decoder every policy of tritool uses (and `tritool bench prefill` times): RMSNorm, rotary
positions, SwiGLU, causal scaled-dot-product attention with a key/value cache for incremental decoding;
`causal=False` makes the same stack a bidirectional encoder (the policies' token mixer).

Sizes: `DecoderSize(dim, layers, heads, ffn)`; `SIZES` holds LLaMA-family widths for the paper's 1B / 3B / 7B
backbones (GPU only) and CPU-sized stand-ins.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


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
