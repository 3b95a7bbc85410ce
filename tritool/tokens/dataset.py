"""Downstream loader: a PyTorch dataset over token shards returning (tokens, positions, trajectory).

tokens: {plane: (L_plane, F_plane)} float32 (continuous) or {plane: (L_plane, p_i*p_j)} int64 FSQ
indices (discrete); positions: (L, 3) long (plane id 0/1/2 = xy/xz/yz, patch row, patch column) in
token order; trajectory: {"xy": (S, 2), "yaw": (S,), "valid": (S,) bool} in the current ego frame, waypoint
k at timestamp_ns + (k - past_steps) * dt_ns (`manifest["trajectory"]`: dt_ns, past_steps, future_steps).
Feed continuous tokens to `tritool.tokens.TriplaneTokenizer` (one linear layer per plane to D_AR).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from tritool.errors import TritoolError
from tritool.model.triplane import PLANES

MANIFEST = "tokens_manifest.json"


class TokenDataset(torch.utils.data.Dataset):
    def __init__(self, root: str | Path, scenes: list[str] | None = None):
        self.root = Path(root)
        p = self.root / MANIFEST
        if not p.exists():
            raise TritoolError("no tokens_manifest.json (not a token export, or export did not finish)", self.root)
        self.manifest = json.loads(p.read_text())
        self.layout = self.manifest["layout"]
        self.mode = self.manifest["mode"]
        self.positions = torch.tensor(
            [(PLANES.index(pl), r, c) for pl, r, c in self.layout["tokens"]], dtype=torch.long)
        self._readers: dict[int, pa.ipc.RecordBatchFileReader] = {}
        self.refs = []
        for i, s in enumerate(self.manifest["shards"]):
            r = self._reader(i)
            for b in range(r.num_record_batches):
                scene = r.get_batch(b).column("scene")[0].as_py()
                if scenes is None or scene in scenes:
                    self.refs.append((i, b))

    def _reader(self, i: int):
        if i not in self._readers:
            path = self.root / self.manifest["shards"][i]["file"]
            if not path.exists():
                raise TritoolError("token shard listed in the manifest is missing", path)
            self._readers[i] = pa.ipc.open_file(pa.memory_map(str(path)))
        return self._readers[i]

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_readers"] = {}
        return d

    def __len__(self):
        return len(self.refs)

    def __getitem__(self, k: int):
        i, b = self.refs[k]
        row = self._reader(i).get_batch(b)
        counts = self.layout["counts"]
        tokens = {}
        for p in PLANES:
            if self.mode == "continuous":
                vals = row.column(f"tokens_{p}").values.to_numpy(zero_copy_only=False)
                tokens[p] = torch.from_numpy(vals.astype(np.float32).reshape(counts[p], -1))
            else:
                vals = row.column(f"codes_{p}").values.to_numpy(zero_copy_only=False)
                tokens[p] = torch.from_numpy(vals.astype(np.int64).reshape(counts[p], -1))
        xy = row.column("traj_xy").values.to_numpy(zero_copy_only=False).reshape(-1, 2)
        traj = {"xy": torch.from_numpy(xy.astype(np.float32)),
                "yaw": torch.from_numpy(row.column("traj_yaw").values.to_numpy(zero_copy_only=False).astype(np.float32)),
                "valid": torch.from_numpy(row.column("traj_valid").values.to_numpy(zero_copy_only=False).astype(bool))}
        return tokens, self.positions, traj
