"""The policy of `tritool bench policy`: the LLaMA-style decoder of `bench prefill` (tritool/bench/prefill.py),
trained to predict future trajectory tokens (tritool/bench/trajectory_tokens.py) from sensor tokens and the past.

Sequence per sample (one timestep of sensor context, as the paper's timestep unit):

    [sensor tokens (L)] [past token] [trajectory token 1] .. [trajectory token T-1]

and the outputs at positions L .. L+T-1 predict trajectory tokens 1 .. T (next-token cross-entropy, the
paper's training loss). Sensor tokens carry a learned embedding per slot on top of the decoder's rotary
positions. The past token is an MLP of the past waypoints (x/20, y/5, cos yaw, sin yaw) and the speed at t0.

Sensor adapters (each maps its inputs to (B, L, D)):
- `none` (past only, L = 0);
- `patch`: 160 pooled image-feature tokens per camera (B, N*160, C) -> one linear layer;
- `triplane`: a Triplane -> patchify + one linear layer per plane (tritool.tokens.TriplaneTokenizer);
- `flex` (Yang et al. 2025, arXiv 2512.10947): K learnable scene tokens are prepended to all image tokens of all
  cameras (+ camera and per-image slot embeddings), a small bidirectional Transformer runs joint self-attention
  over both, and only the K updated scene tokens go on (a linear layer to D). No camera geometry is used.

Sampling: the prefix goes through the decoder once (the prefill, whose key/value cache is kept), then tokens
are drawn one at a time: greedily (argmax: the most likely trajectory, scored by ADE/FDE) and K times by
ancestral sampling from the softmax at temperature 1 (scored by minADE_K).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from tritool.bench.prefill import Decoder, DecoderSize
from tritool.model.triplane import Triplane
from tritool.tokens.patchify import TokenLayout, TriplaneTokenizer

PAST_FEATURES = 4  # per past waypoint: x/20, y/5, cos yaw, sin yaw


def past_features(past_xy: torch.Tensor, past_yaw: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
    """past_xy (B, P+1, 2), past_yaw (B, P+1), v0 (B,) -> (B, 4 (P+1) + 1) policy input."""
    f = torch.stack([past_xy[..., 0] / 20.0, past_xy[..., 1] / 5.0, past_yaw.cos(), past_yaw.sin()], -1)
    return torch.cat([f.flatten(1), (v0 / 10.0)[:, None]], 1)


class NoSensor(nn.Module):
    n_tokens = 0

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x) -> torch.Tensor:
        B = x.shape[0]
        return torch.zeros(B, 0, self.dim, device=x.device)


class PatchSensor(nn.Module):
    """(B, L, C) image-patch tokens -> (B, L, D)."""

    def __init__(self, in_channels: int, n_tokens: int, dim: int):
        super().__init__()
        self.n_tokens = n_tokens
        self.proj = nn.Linear(in_channels, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)


class TriplaneSensor(nn.Module):
    """Triplane, its planes as a tuple, or already patchified {plane: (B, L_p, F_p)} (token exports) ->
    patchify + linear per plane -> (B, L, D)."""

    def __init__(self, layout: TokenLayout, dim: int):
        super().__init__()
        self.tokenizer = TriplaneTokenizer(layout, dim)
        self.n_tokens = sum(layout.counts().values())

    def forward(self, planes) -> torch.Tensor:
        if isinstance(planes, (Triplane, dict)):
            return self.tokenizer(planes)
        return self.tokenizer(Triplane(*planes))


class FlexSensor(nn.Module):
    """Flex scene encoder: K scene tokens + all image tokens -> joint self-attention -> the K scene tokens."""

    def __init__(self, in_channels: int, n_cams: int, tokens_per_image: int, n_scene: int, size: DecoderSize):
        super().__init__()
        d = size.dim
        self.n_tokens = n_scene
        self.n_cams, self.per_image = n_cams, tokens_per_image
        self.inp = nn.Linear(in_channels, d)
        self.cam = nn.Parameter(torch.randn(n_cams, 1, d) * 0.02)  # camera embedding (which camera, not where)
        self.slot = nn.Parameter(torch.randn(1, tokens_per_image, d) * 0.02)  # position inside an image
        self.scene = nn.Parameter(torch.randn(n_scene, d) * 0.02)
        self.encoder = Decoder(size, causal=False)
        self.out = nn.Linear(d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, n_cams * tokens_per_image, C) in camera-major order -> (B, n_scene, D)."""
        B = x.shape[0]
        img = self.inp(x).view(B, self.n_cams, self.per_image, -1) + self.cam + self.slot
        seq = torch.cat([self.scene.expand(B, -1, -1), img.flatten(1, 2)], 1)
        return self.out(self.encoder(seq)[:, : self.n_tokens])


class Policy(nn.Module):
    def __init__(self, sensor: nn.Module, size: DecoderSize, past_dim: int, vocab: int, n_traj_tokens: int,
                 token_dropout: float = 0.0):
        super().__init__()
        d = size.dim
        self.sensor = sensor
        self.token_dropout = token_dropout  # training only: each sensor token is zeroed with this probability
        self.slots = nn.Parameter(torch.randn(max(sensor.n_tokens, 1), d) * 0.02)
        self.past = nn.Sequential(nn.Linear(past_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.tok = nn.Embedding(vocab, d)
        self.decoder = Decoder(size)
        self.head = nn.Linear(d, vocab)
        self.n_traj_tokens = n_traj_tokens
        self.vocab = vocab
        self.apply(_init)

    @property
    def sensor_tokens(self) -> int:
        return self.sensor.n_tokens

    def prefix(self, sensor_in, past: torch.Tensor) -> torch.Tensor:
        """Sensor tokens (+ slot embeddings) and the past token: (B, L + 1, D)."""
        s = self.sensor(sensor_in if sensor_in is not None else past)
        if s.shape[1] and self.training and self.token_dropout > 0:
            s = s * (torch.rand(s.shape[:2], device=s.device) >= self.token_dropout)[..., None]
        if s.shape[1]:
            s = s + self.slots[: s.shape[1]]
        return torch.cat([s, self.past(past)[:, None]], 1)

    def forward(self, sensor_in, past: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: tokens (B, T) -> logits (B, T, V) for tokens 1..T."""
        x = torch.cat([self.prefix(sensor_in, past), self.tok(tokens[:, :-1])], 1)
        h = self.decoder(x)
        L = h.shape[1] - tokens.shape[1]
        return self.head(h[:, L:])

    def loss(self, sensor_in, past, tokens) -> torch.Tensor:
        logits = self.forward(sensor_in, past, tokens)
        return nn.functional.cross_entropy(logits.reshape(-1, self.vocab), tokens.reshape(-1))

    @torch.no_grad()
    def prefill(self, sensor_in, past) -> tuple[torch.Tensor, list[dict]]:
        """The prefix through the decoder once: (logits of trajectory token 1 (B, V), key/value caches)."""
        caches = [{} for _ in self.decoder.blocks]
        h = self.decoder(self.prefix(sensor_in, past), caches)
        return self.head(h[:, -1]), caches

    @torch.no_grad()
    def generate(self, sensor_in, past, n_samples: int, generator: torch.Generator | None = None,
                 temperature: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """(greedy tokens (B, T), sampled tokens (B, n_samples, T)); one prefill, then incremental decoding of
        1 + n_samples streams per case."""
        logits, caches = self.prefill(sensor_in, past)
        B = logits.shape[0]
        S = 1 + n_samples
        for c in caches:
            c["k"] = c["k"].repeat_interleave(S, 0)
            c["v"] = c["v"].repeat_interleave(S, 0)
        logits = logits.repeat_interleave(S, 0)
        greedy_row = (torch.arange(B * S) % S) == 0
        out = []
        for t in range(self.n_traj_tokens):
            probs = torch.softmax(logits / temperature, -1)
            drawn = torch.multinomial(probs, 1, generator=generator)[:, 0]
            tok = torch.where(greedy_row, logits.argmax(-1), drawn)
            out.append(tok)
            if t + 1 < self.n_traj_tokens:
                h = self.decoder(self.tok(tok)[:, None], caches)
                logits = self.head(h[:, -1])
        seq = torch.stack(out, 1).view(B, S, -1)
        return seq[:, 0], seq[:, 1:]


def _init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.normal_(m.weight, std=0.02)


def lr_at(step: int, steps: int, lr: float, warmup: int) -> float:
    """Linear warm-up, then cosine to lr / 10."""
    if step < warmup:
        return lr * (step + 1) / warmup
    p = (step - warmup) / max(1, steps - warmup)
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))
