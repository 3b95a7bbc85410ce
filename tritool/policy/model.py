"""The policy: one small autoregressive LLaMA-style decoder (tritool.policy.decoder) that predicts future
trajectory tokens (tritool.policy.trajectory_tokens) from sensor tokens and the past.

Sequence per sample (one timestep of sensor context, the paper's unit):

    [sensor tokens (L)] [past token] [trajectory token 1] .. [trajectory token T-1]

The outputs at positions L .. L+T-1 predict trajectory tokens 1 .. T (next-token cross-entropy, the paper's
training loss). The past token is an MLP of the past waypoints (x/20, y/5, cos yaw, sin yaw) and the speed at
t0 (`past_features`), or of the speed alone (`speed_features`: the no-past ablation).

The sensor path is the same for every variant but its input layer (`Sensor.embed`, a per-token linear layer
to the width D of whatever the variant reads), so that token counts and what the tokens hold are compared,
not adapters:

    inputs -> Sensor.embed (fixed per-channel standardisation with training statistics + linear to D)
           -> + a learned embedding per input slot
           -> the token mixer: the same bidirectional Transformer (`mixer_layers` blocks of width D) for all
           -> Sensor.select (every token; Flex: only its K scene queries go on)

Sensors: `NoSensor` (L = 0), `PatchSensor` (160 pooled image-feature tokens per camera), `TriplaneSensor`
(patchified planes or the token dicts export-tokens writes: one linear layer per plane,
tritool.tokens.TriplaneTokenizer), `TriplaneFtSensor` (the autoencoder's last lifting set(s) and output layers
train with the policy, from the cached query states before them), `FlexSensor` (Yang et al. 2025, arXiv
2512.10947: K learnable scene queries prepended to all image tokens of all cameras; the mixer's joint
self-attention over both; only the K queries go on; no camera geometry).

Sampling: the prefix goes through the decoder once (the prefill, whose key/value cache is kept), then tokens
are drawn one at a time: greedily (argmax: the most likely trajectory, scored by ADE/FDE) and K times by
ancestral sampling from the softmax at a temperature (scored by minADE_K).
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn

from tritool.model.triplane import Triplane
from tritool.policy.decoder import Decoder, DecoderSize
from tritool.model.triplane import PLANES
from tritool.tokens.patchify import TokenLayout, TriplaneTokenizer, patchify_triplane

PAST_FEATURES = 4  # per past waypoint: x/20, y/5, cos yaw, sin yaw


def past_features(past_xy: torch.Tensor, past_yaw: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
    """past_xy (B, P+1, 2), past_yaw (B, P+1), v0 (B,) -> (B, 4 (P+1) + 1) policy input."""
    f = torch.stack([past_xy[..., 0] / 20.0, past_xy[..., 1] / 5.0, past_yaw.cos(), past_yaw.sin()], -1)
    return torch.cat([f.flatten(1), speed_features(v0)], 1)


def speed_features(v0: torch.Tensor) -> torch.Tensor:
    """v0 (B,) m/s -> (B, 1): the current speed only (the no-past ablation's input)."""
    return (v0 / 10.0)[:, None]


class Standardise(nn.Module):
    """(x - mean) / std along the last axis with fixed statistics (buffers; saved with the policy)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).clamp_min(1e-4).clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def _identity_stats(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.zeros(n), torch.ones(n)


class NoSensor(nn.Module):
    """No sensor tokens (past only)."""

    n_in = n_out = 0

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def embed(self, x) -> torch.Tensor:
        return torch.zeros(x.shape[0], 0, self.dim, device=x.device)

    def select(self, h: torch.Tensor) -> torch.Tensor:
        return h


class PatchSensor(nn.Module):
    """(B, L, C) image-patch tokens -> standardise + linear -> (B, L, D)."""

    def __init__(self, channels: int, n_tokens: int, dim: int, stats: tuple | None = None):
        super().__init__()
        self.n_in = self.n_out = n_tokens
        self.norm = Standardise(*(stats or _identity_stats(channels)))
        self.proj = nn.Linear(channels, dim)

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.norm(x))

    def select(self, h: torch.Tensor) -> torch.Tensor:
        return h


class TriplaneSensor(nn.Module):
    """A Triplane, its planes as a tuple, or already patchified tokens {plane: (B, L_p, F_p)} (what
    export-tokens writes, tritool.tokens.TokenDataset) -> per plane: standardise each channel, linear -> (B, L, D).

    plane_stats: {plane: (mean (D_f,), std (D_f,))} per plane channel; a token feature f of a plane holds
    channel f % D_f (tritool.tokens.patchify's feature order), so the statistics tile over the patch."""

    def __init__(self, layout: TokenLayout, dim: int, plane_stats: dict | None = None):
        super().__init__()
        self.layout = layout
        self.tokenizer = TriplaneTokenizer(layout, dim)
        self.n_in = self.n_out = sum(layout.counts().values())
        norms = {}
        for p in PLANES:
            m, s = (plane_stats or {}).get(p, _identity_stats(layout.channels))
            reps = layout.feature_dim(p) // layout.channels
            norms[p] = Standardise(torch.as_tensor(m).repeat(reps), torch.as_tensor(s).repeat(reps))
        self.norm = nn.ModuleDict(norms)

    def tokens(self, planes) -> dict[str, torch.Tensor]:
        if isinstance(planes, dict):
            return planes
        return patchify_triplane(planes if isinstance(planes, Triplane) else Triplane(*planes), self.layout)

    def embed(self, planes) -> torch.Tensor:
        toks = self.tokens(planes)
        return self.tokenizer({p: self.norm[p](toks[p]) for p in PLANES})

    def select(self, h: torch.Tensor) -> torch.Tensor:
        return h


class TriplaneFtSensor(TriplaneSensor):
    """Triplane tokens whose last lifting set(s) train with the policy: input (query states after set k-1
    (B, Q, dim), image features (B, N, C, Hf, Wf), K (B, N, 3, 3), T_ego_cam (B, N, 4, 4)); the lifting's
    sets k.. and output layers (a copy of the autoencoder's, so training starts from its frozen planes) make
    the planes, then the TriplaneSensor path. The query positions and the earlier sets stay frozen."""

    def __init__(self, lifting: nn.Module, first_set: int, image_hw: tuple[int, int], layout: TokenLayout,
                 dim: int, plane_stats: dict | None = None):
        super().__init__(layout, dim, plane_stats)
        self.lifting = copy.deepcopy(lifting)
        self.first_set = int(first_set)
        self.image_hw = tuple(image_hw)
        trained = [*self.lifting.sets[self.first_set:], self.lifting.out_proj, self.lifting.out_norm]
        keep = {id(p) for m in trained for p in m.parameters()}
        for p in self.lifting.parameters():
            p.requires_grad_(id(p) in keep)

    def embed(self, x) -> torch.Tensor:
        states, feats, K, T = x
        planes = self.lifting(feats, K, T, self.image_hw, start=(self.first_set, states))
        return super().embed(planes)


class FlexSensor(nn.Module):
    """Flex scene queries: K learned queries + the (B, L, C) image tokens of all cameras (standardise + linear)
    go through the mixer together; only the K queries go on."""

    def __init__(self, channels: int, n_tokens: int, n_queries: int, dim: int, stats: tuple | None = None):
        super().__init__()
        self.n_in, self.n_out = n_queries + n_tokens, n_queries
        self.norm = Standardise(*(stats or _identity_stats(channels)))
        self.proj = nn.Linear(channels, dim)
        self.queries = nn.Parameter(torch.randn(n_queries, dim) * 0.02)

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.queries.expand(x.shape[0], -1, -1), self.proj(self.norm(x))], 1)

    def select(self, h: torch.Tensor) -> torch.Tensor:
        return h[:, : self.n_out]


class Policy(nn.Module):
    """sensor (one of the sensors above) + slot embeddings + token mixer + past MLP + decoder + head."""

    def __init__(self, sensor: nn.Module, size: DecoderSize, past_dim: int, vocab: int, n_traj_tokens: int,
                 mixer_layers: int = 1, token_dropout: float = 0.0):
        super().__init__()
        d = size.dim
        self.sensor = sensor
        self.token_dropout = token_dropout  # training only: each embedded sensor token is zeroed with this probability
        self.slots = nn.Parameter(torch.randn(sensor.n_in, d) * 0.02) if sensor.n_in else None
        mixer = DecoderSize(d, mixer_layers, size.heads, size.ffn)
        self.mixer = Decoder(mixer, causal=False) if sensor.n_in and mixer_layers > 0 else None
        self.past = nn.Sequential(nn.Linear(past_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.tok = nn.Embedding(vocab, d)
        self.decoder = Decoder(size)
        self.head = nn.Linear(d, vocab)
        self.n_traj_tokens = n_traj_tokens
        self.vocab = vocab
        for name, m in self.named_modules():
            if not name.startswith("sensor.lifting"):  # the fine-tuned lifting keeps the autoencoder's weights
                _init(m)

    @property
    def sensor_tokens(self) -> int:
        return self.sensor.n_out

    def parameter_counts(self) -> dict[str, int]:
        """Trainable parameters per part: the sensor's input layer (+ its queries / lifting), slot embeddings,
        token mixer, the rest (past MLP, decoder, embeddings, head), total."""
        def n(params):
            return sum(p.numel() for p in params if p.requires_grad)

        parts = {"sensor": n(self.sensor.parameters()), "slots": n([self.slots] if self.slots is not None else []),
                 "mixer": n(self.mixer.parameters()) if self.mixer is not None else 0}
        parts["decoder"] = n(self.parameters()) - sum(parts.values())
        parts["total"] = n(self.parameters())
        return parts

    def sensor_sequence(self, sensor_in, batch: int, device) -> torch.Tensor:
        """Sensor inputs -> the decoder's sensor tokens (B, L, D)."""
        if not self.sensor.n_in:
            return torch.zeros(batch, 0, self.decoder.norm.weight.shape[0], device=device)
        s = self.sensor.embed(sensor_in)
        if self.training and self.token_dropout > 0:
            s = s * (torch.rand(s.shape[:2], device=s.device) >= self.token_dropout)[..., None]
        s = s + self.slots
        if self.mixer is not None:
            s = self.mixer(s)
        return self.sensor.select(s)

    def prefix(self, sensor_in, past: torch.Tensor) -> torch.Tensor:
        """Sensor tokens and the past token: (B, L + 1, D)."""
        s = self.sensor_sequence(sensor_in, past.shape[0], past.device)
        return torch.cat([s, self.past(past)[:, None]], 1)

    def forward(self, sensor_in, past: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: tokens (B, T) -> logits (B, T, V) for tokens 1..T."""
        x = torch.cat([self.prefix(sensor_in, past), self.tok(tokens[:, :-1])], 1)
        h = self.decoder(x)
        L = h.shape[1] - tokens.shape[1]
        return self.head(h[:, L:])

    def token_nll(self, sensor_in, past, tokens) -> torch.Tensor:
        """(B, T) cross-entropy (nats) of each trajectory token under teacher forcing."""
        logits = self.forward(sensor_in, past, tokens)
        return nn.functional.cross_entropy(logits.reshape(-1, self.vocab), tokens.reshape(-1),
                                           reduction="none").view(tokens.shape)

    def loss(self, sensor_in, past, tokens) -> torch.Tensor:
        return self.token_nll(sensor_in, past, tokens).mean()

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
