"""Anchor samples for policy training and scoring: trajectories, targets, sensor inputs, splits.

An anchor is one frame at t0 with 1 s of past and 5 s of future ego trajectory (ego frame at t0). The document
the samples are built from (`tritool.bench.policy_data.encode_anchors` writes it) holds, per anchor A:

    scene, scenario, group (scenario; obstacle split by manoeuvre), frame_index   lists of A
    past_steps P                                  waypoints before t0 (10: 1 s at 10 Hz)
    xy (A, S, 2), yaw (A, S)                      past + t0 + future waypoints, S = P + 1 + F
    objects (A, M, F + 1, 5), objects_valid (A, M)  boxes (x, y, yaw, length, width) at t0 and every waypoint
    features (A, N, C, Hf, Wf)                     image-encoder output (float16)
    planes_xy / planes_xz / planes_yz              the autoencoder's triplane (float16)
    K (A, N, 3, 3), T_ego_cam (A, N, 4, 4)         calibration at the encoder's input size
    lift_state (A, Q, dim), optional              lifting query states before its last set (float16)

Inputs are standardised per channel with statistics of the training anchors only (`stats`), inside each
policy's sensor (tritool.policy.model.Standardise).
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import torch

from tritool.errors import TritoolError
from tritool.policy.model import past_features, speed_features
from tritool.policy.trajectory_tokens import TrajectoryTokenizer, speed_at_t0
from tritool.model.triplane import PLANES
from tritool.tokens.encode import patch_tokens


class Samples:
    """Anchors of `doc` split into train (fitted on), val (picks the kept step) and test (scored) by scene."""

    def __init__(self, doc: dict, splits: dict[str, list[str]], tokenizer: TrajectoryTokenizer | None = None,
                 traj_tokens: np.ndarray | None = None):
        self.doc = doc
        self.tokenizer = tokenizer or TrajectoryTokenizer()
        scenes = list(doc["scene"])
        self.scene = np.asarray(scenes)
        self.scenario = np.asarray(doc["scenario"])
        self.group = np.asarray(doc.get("group", doc["scenario"]))
        self.splits = {k: list(v) for k, v in splits.items()}
        seen: dict[str, str] = {}
        for name, members in self.splits.items():
            for s in members:
                if s in seen:
                    raise TritoolError(f"scene {s} is in both the {seen[s]} and the {name} split")
                seen[s] = name
        self.idx = {name: torch.tensor([i for i, s in enumerate(scenes) if s in set(members)], dtype=torch.long)
                    for name, members in self.splits.items()}
        for name in ("train", "test"):
            if not len(self.idx.get(name, [])):
                raise TritoolError(f"the policy samples need anchors in the {name} split")
        xy, yaw = np.asarray(doc["xy"], dtype=np.float64), np.asarray(doc["yaw"], dtype=np.float64)
        self.past_steps = P = int(doc["past_steps"])
        self.past_xy = xy[:, : P + 1]
        self.future = xy[:, P + 1:]
        self.v0 = np.array([speed_at_t0(p) for p in self.past_xy])
        if traj_tokens is None:
            traj_tokens = trajectory_targets(self.future, self.v0, self.tokenizer)
        self.tokens = torch.as_tensor(np.asarray(traj_tokens), dtype=torch.long)
        v0 = torch.from_numpy(self.v0).float()
        self.past = past_features(torch.from_numpy(self.past_xy).float(), torch.from_numpy(yaw[:, : P + 1]).float(), v0)
        self.speed = speed_features(v0)

    def __len__(self) -> int:
        return len(self.scene)

    def past_input(self, idx: torch.Tensor, with_past: bool = True) -> torch.Tensor:
        return (self.past if with_past else self.speed)[idx]

    # ------------------------------------------------------------------------------ sensor inputs
    @cached_property
    def patch(self) -> torch.Tensor:
        """(A, N * 160, C) float32: the shared patch tokens of every anchor (tritool.tokens.encode.patch_tokens)."""
        feats = self.doc["features"]
        return torch.cat([patch_tokens(feats[c].float()) for c in torch.arange(len(feats)).split(64)])

    def planes(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The cached float16 planes of anchors idx."""
        return tuple(self.doc[f"planes_{p}"][idx] for p in PLANES)

    @cached_property
    def stats(self) -> dict:
        """Per-channel (mean, std) over the training anchors: "patch" (C,), "planes" {plane: (D_f,)}."""
        tr = self.idx["train"]
        out = {"patch": _channel_stats(self.patch, tr, channel_dim=2)}
        out["planes"] = {p: _channel_stats(self.doc[f"planes_{p}"], tr, channel_dim=1) for p in PLANES}
        return out

    @cached_property
    def lifting(self) -> torch.nn.Module:
        """The autoencoder's lifting (the fine-tuned variants start from a copy), from the checkpoint the
        document was encoded with (refused when its sha256 differs)."""
        from pathlib import Path

        from tritool.store.writer import sha256_file
        from tritool.engine.checkpoint import load_model

        ckpt = Path(self.doc["checkpoint"])
        if sha256_file(ckpt) != self.doc["checkpoint_sha256"]:
            raise TritoolError("checkpoint changed since the anchors were encoded", ckpt)
        return load_model(ckpt, "cpu")[0].lifting

    # ------------------------------------------------------------------------------ metadata
    @property
    def lift_first_set(self) -> int:
        """The first lifting set the fine-tuned variants train (lift_state is the query state before it)."""
        return int(self.doc["lift_first_set"])

    @property
    def image_hw(self) -> tuple[int, int]:
        return tuple(int(v) for v in self.doc["image_hw"])

    @property
    def grid(self) -> tuple[int, int, int]:
        return tuple(int(g) for g in self.doc["grid"])

    @property
    def feat_dim(self) -> int:
        return int(self.doc["feat_dim"])

    @property
    def n_cams(self) -> int:
        return len(self.doc["cameras"])


def trajectory_targets(future_xy: np.ndarray, v0: np.ndarray, tokenizer: TrajectoryTokenizer) -> np.ndarray:
    """(A, n_tokens) trajectory tokens of every anchor's ground-truth future (A, F, 2)."""
    return np.stack([tokenizer.encode(f, v) for f, v in zip(future_xy, v0)])


def _channel_stats(x: torch.Tensor, idx: torch.Tensor, channel_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std (C,) per channel over the anchors idx (and every other axis), accumulated in float64 chunks."""
    C = x.shape[channel_dim]
    total, sq, n = torch.zeros(C, dtype=torch.float64), torch.zeros(C, dtype=torch.float64), 0
    dims = [d for d in range(x.dim()) if d != channel_dim]
    for chunk in idx.split(64):
        v = x[chunk].double()
        total += v.sum(dim=dims)
        sq += (v * v).sum(dim=dims)
        n += v.numel() // C
    mean = total / n
    std = (sq / n - mean * mean).clamp_min(0).sqrt().clamp_min(1e-4)
    return mean.float(), std.float()
