"""Train the policy of `tritool bench policy` on exported triplane tokens (README example).

    python examples/train_waypoints.py runs/demo/tokens --steps 50 [--horizon 5]

The tokens of one frame go through the benchmark's `TriplaneSensor` (tritool.policy.model: per-channel
standardisation, tritool.tokens.TriplaneTokenizer's linear layer per plane to D_AR, a learned embedding per
token slot, the token mixer) into the same small LLaMA-style decoder, after which come the past-trajectory
token and the trajectory tokens: each is 0.5 s of (acceleration, curvature), decoded to 10 Hz waypoints
(tritool/policy/trajectory_tokens.py). `--horizon` is
the number of future waypoints (a multiple of 5; the bundled 8-frame scenes have 5 only for their first
frames, so only those frames train). Loss: next-token cross-entropy; every 10 steps it also prints the L1
of the greedy trajectory. The full benchmark, with held-out scenes and baselines, is `tritool bench policy`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tritool.policy.decoder import DecoderSize  # noqa: E402
from tritool.policy.model import PAST_FEATURES, Policy, TriplaneSensor, lr_at, past_features  # noqa: E402
from tritool.policy.trajectory_tokens import TrajectoryTokenizer  # noqa: E402
from tritool.tokens import TokenDataset  # noqa: E402
from tritool.tokens.patchify import TokenLayout  # noqa: E402


def load_samples(ds: TokenDataset, past: int, horizon: int, tokenizer: TrajectoryTokenizer):
    """Frames whose next `horizon` waypoints exist: (token dicts, past features, trajectory tokens, v0, future)."""
    toks, feats, targets, v0s, futures = [], [], [], [], []
    for i in range(len(ds)):
        tokens, _, traj = ds[i]
        xy, yaw, valid = traj["xy"].double().numpy(), traj["yaw"].double().numpy(), traj["valid"].numpy()
        fut = slice(past + 1, past + 1 + horizon)
        if not valid[fut].all():
            continue
        xy = np.where(valid[:, None], xy, 0.0)
        # speed at t0 from the last past step, or from the first future one at the start of a scene
        a, b = (past - 1, past) if past >= 1 and valid[past - 1] else (past, past + 1)
        v0 = float(np.linalg.norm(xy[b] - xy[a]) / tokenizer.dt_s)
        toks.append(tokens)
        feats.append(past_features(torch.from_numpy(xy[None, : past + 1]).float(),
                                   torch.from_numpy(yaw[None, : past + 1]).float(), torch.tensor([v0]))[0])
        targets.append(torch.from_numpy(tokenizer.encode(xy[fut], v0)))
        v0s.append(v0)
        futures.append(xy[fut])
    return toks, feats, targets, np.array(v0s), np.array(futures)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("tokens", type=Path)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--horizon", type=int, default=5, help="future waypoints to predict (a multiple of 5)")
    ap.add_argument("--dim", type=int, default=64)
    a = ap.parse_args(argv)
    torch.manual_seed(0)
    ds = TokenDataset(a.tokens)
    if ds.mode != "continuous":
        raise SystemExit("this example needs continuous tokens (export-tokens --mode continuous)")
    lay = ds.layout
    layout = TokenLayout(tuple(lay["grid"]), tuple(lay["patch"]), lay["halfplane"], lay["channels"])
    past = ds.manifest["trajectory"]["past_steps"]
    tokenizer = TrajectoryTokenizer(future_steps=a.horizon, steps_per_token=5)
    toks, feats, targets, v0, future = load_samples(ds, past, a.horizon, tokenizer)
    if not toks:
        raise SystemExit(f"no frame of {a.tokens} has {a.horizon} future waypoints")
    size = DecoderSize(a.dim, 2, 4, int(a.dim * 2.7))
    model = Policy(TriplaneSensor(layout, a.dim), size, PAST_FEATURES * (past + 1) + 1, tokenizer.vocab,
                   tokenizer.n_tokens)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    g = torch.Generator().manual_seed(0)
    for step in range(1, a.steps + 1):
        idx = torch.randint(len(toks), (min(4, len(toks)),), generator=g).tolist()
        batch = {p: torch.stack([toks[i][p] for i in idx]) for p in toks[0]}
        for group in opt.param_groups:
            group["lr"] = lr_at(step - 1, a.steps, 1e-3, max(1, a.steps // 10))
        loss = model.loss(batch, torch.stack([feats[i] for i in idx]), torch.stack([targets[i] for i in idx]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 10 == 0 or step == 1:
            model.eval()
            greedy, _ = model.generate(batch, torch.stack([feats[i] for i in idx]), 0)
            model.train()
            pred = tokenizer.decode(greedy.numpy(), v0[idx])
            l1 = np.abs(pred - future[idx]).sum(-1).mean()
            print(f"step {step:4d}  token cross-entropy {loss.item():.3f}  waypoint L1 {l1:.3f} m")


if __name__ == "__main__":
    main()
