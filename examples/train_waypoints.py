"""Train a tiny next-waypoint policy on exported triplane tokens (README example).

    python examples/train_waypoints.py runs/demo/tokens --steps 50

Tokens -> TriplaneTokenizer (patchify + one linear layer per plane to D_AR, SPEC §5) + learned token-position
embeddings -> a 2-layer Transformer encoder -> mean pool -> the next K future ego waypoints (x, y) in the
current ego frame, L1 on the valid ones. Uses only `tritool.tokens`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tritool.tokens import TokenDataset, TriplaneTokenizer  # noqa: E402
from tritool.tokens.patchify import TokenLayout  # noqa: E402


class WaypointPolicy(nn.Module):
    def __init__(self, layout: TokenLayout, positions: torch.Tensor, horizon: int, d: int = 64):
        super().__init__()
        self.tokenizer = TriplaneTokenizer(layout, d_ar=d)
        self.plane_emb = nn.Embedding(3, d)
        self.row_emb = nn.Embedding(int(positions[:, 1].max()) + 1, d)
        self.col_emb = nn.Embedding(int(positions[:, 2].max()) + 1, d)
        layer = nn.TransformerEncoderLayer(d, 4, 2 * d, batch_first=True)
        self.body = nn.TransformerEncoder(layer, 2)
        self.head = nn.Linear(d, 2 * horizon)
        self.horizon = horizon

    def forward(self, tokens: dict, positions: torch.Tensor) -> torch.Tensor:
        x = self.tokenizer(tokens)
        pos = positions[0]
        x = x + self.plane_emb(pos[:, 0]) + self.row_emb(pos[:, 1]) + self.col_emb(pos[:, 2])
        return self.head(self.body(x).mean(1)).view(-1, self.horizon, 2)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("tokens", type=Path)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--horizon", type=int, default=5, help="future waypoints to predict")
    a = ap.parse_args(argv)
    torch.manual_seed(0)
    ds = TokenDataset(a.tokens)
    if ds.mode != "continuous":
        raise SystemExit("this example needs continuous tokens (export-tokens --mode continuous)")
    lay = ds.layout
    layout = TokenLayout(tuple(lay["grid"]), tuple(lay["patch"]), lay["halfplane"], lay["channels"])
    past = ds.manifest["trajectory"]["past_steps"]
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True)
    model = WaypointPolicy(layout, ds.positions, a.horizon)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    step = 0
    while step < a.steps:
        for tokens, positions, traj in loader:
            future = traj["xy"][:, past + 1: past + 1 + a.horizon]
            valid = traj["valid"][:, past + 1: past + 1 + a.horizon]
            pred = model(tokens, positions)
            loss = ((pred - future).abs().sum(-1) * valid).sum() / valid.sum().clamp(min=1)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            if step % 10 == 0 or step == 1:
                print(f"step {step:4d}  waypoint L1 {loss.item():.3f} m")
            if step >= a.steps:
                break


if __name__ == "__main__":
    main()
