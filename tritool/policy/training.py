"""Training and prediction of one policy variant on anchor samples (the same rule for every variant).

Training: AdamW, linear warm-up + cosine to lr / 10, `steps` steps of `batch` training anchors in a seeded epoch
order, gradient norm clipped to 1. Every `eval_every` steps the teacher-forced loss on the validation scenes
(neither fitted on nor scored) is measured, and the weights of the best such step are kept.
Prediction: greedy + K sampled token sequences per anchor, decoded to 10 Hz waypoints, and the teacher-forced
negative log-likelihood of the true tokens.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from tritool.policy.decoder import DecoderSize
from tritool.policy.model import lr_at
from tritool.policy.samples import Samples
from tritool.policy.variants import Variant, sensor_inputs


@dataclass
class PolicyConfig:
    dim: int = 64
    layers: int = 2  # decoder blocks
    heads: int = 4
    ffn: int = 172
    mixer_layers: int = 1  # the token mixer every sensor variant gets (bidirectional blocks of width dim)
    steps: int = 300
    batch: int = 8
    lr: float = 2e-3
    weight_decay: float = 0.01
    token_dropout: float = 0.0  # training-time dropout of whole sensor tokens (the same for every variant)
    eval_every: int = 50  # steps between validation losses (the best step's weights are kept)
    samples: int = 6  # K of minADE_K
    temperature: float = 1.0

    @property
    def size(self) -> DecoderSize:
        return DecoderSize(self.dim, self.layers, self.heads, self.ffn)


def _batch(v: Variant, data: Samples, idx: torch.Tensor):
    return sensor_inputs(v, data, idx), data.past_input(idx, v.past), data.tokens[idx]


def train_policy(model, data: Samples, v: Variant, cfg: PolicyConfig, seed: int) -> dict:
    """Train in place; returns {train_s, first_loss, final_loss, best_step, best_val_loss, val_curve}."""
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    g = torch.Generator().manual_seed(int(seed) * 7919 + 17)
    train_idx, val_idx = data.idx["train"], data.idx.get("val", torch.empty(0, dtype=torch.long))
    order = torch.empty(0, dtype=torch.long)
    losses, curve = [], []
    best = (math.inf, 0, None)
    t0 = time.perf_counter()
    model.train()
    for step in range(cfg.steps):
        if len(order) < cfg.batch:
            order = torch.cat([order, torch.randperm(len(train_idx), generator=g)])
        idx = train_idx[order[: cfg.batch]]
        order = order[cfg.batch:]
        for group in opt.param_groups:
            group["lr"] = lr_at(step, cfg.steps, cfg.lr, max(1, cfg.steps // 10))
        loss = model.loss(*_batch(v, data, idx))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        losses.append(float(loss.detach()))
        if len(val_idx) and cfg.eval_every and ((step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps):
            val = float(token_nll(model, data, v, val_idx).mean())
            curve.append([step + 1, val])
            if val < best[0]:
                best = (val, step + 1, copy.deepcopy(model.state_dict()))
            model.train()
    model.eval()
    if best[2] is not None:
        model.load_state_dict(best[2])
    tail = losses[-max(1, len(losses) // 10):]
    return {"train_s": time.perf_counter() - t0, "first_loss": losses[0], "final_loss": float(np.mean(tail)),
            "best_step": best[1] if best[2] is not None else cfg.steps,
            "best_val_loss": best[0] if best[2] is not None else None, "val_curve": curve}


@torch.no_grad()
def token_nll(model, data: Samples, v: Variant, idx: torch.Tensor, chunk: int = 32) -> np.ndarray:
    """(len(idx), T) teacher-forced cross-entropy (nats) of each true trajectory token."""
    model.eval()
    out = [model.token_nll(*_batch(v, data, c)).numpy() for c in idx.split(chunk)]
    return np.concatenate(out) if out else np.zeros((0, data.tokenizer.n_tokens))


@torch.no_grad()
def predict(model, data: Samples, v: Variant, idx: torch.Tensor, cfg: PolicyConfig, seed: int,
            chunk: int = 32) -> dict:
    """{"greedy": (N, F, 2), "sampled": (N, K, F, 2) waypoints, "nll": (N, T)} for anchors idx."""
    model.eval()
    g = torch.Generator().manual_seed(int(seed) * 104729 + 3)
    greedy, sampled = [], []
    for c in idx.split(chunk):
        gt, st = model.generate(sensor_inputs(v, data, c), data.past_input(c, v.past), cfg.samples, g,
                                cfg.temperature)
        greedy.append(gt.numpy())
        sampled.append(st.numpy())
    v0 = data.v0[idx.numpy()]
    tk = data.tokenizer
    return {"greedy": tk.decode(np.concatenate(greedy), v0),
            "sampled": tk.decode(np.concatenate(sampled), v0[:, None]),
            "nll": token_nll(model, data, v, idx, chunk)}
