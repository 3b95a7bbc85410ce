"""Downstream loader: a PyTorch dataset over token shards returning (tokens, positions, trajectory).

tokens: {plane: (L_plane, F_plane)} float32 (continuous) or {plane: (L_plane, p_i*p_j)} int64 FSQ
indices (discrete); positions: (L, 3) long (plane id 0/1/2 = xy/xz/yz, patch row, patch column) in
token order; trajectory: {"xy": (S, 2), "yaw": (S,), "valid": (S,) bool} in the current ego frame, waypoint
k at timestamp_ns + (k - past_steps) * dt_ns (`manifest["trajectory"]`: dt_ns, past_steps, future_steps).
Feed continuous tokens to `tritool.tokens.TriplaneTokenizer` (one linear layer per plane to D_AR).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from tritool.data.frame_shards import RowRef, read_manifest, shard_file_problem, unique_rows
from tritool.errors import TritoolError
from tritool.model.triplane import PLANES
from tritool.tokens.patchify import TokenLayout
from tritool.tokens.schema import SCHEMA_FILE, TOKENS_FORMAT, TOKENS_MANIFEST, TOKENS_VERSION, token_schema

class TokenDataset(torch.utils.data.Dataset):
    """Token shards of one export-tokens folder. The manifest is untrusted and checked as frame manifests are
    (tritool.data.frame_shards.read_manifest: schema, shard paths inside the folder, nothing listed twice) and its
    layout against the token layout it describes; each shard must lie inside the folder (symlinks resolved),
    match its size and (verify, default on) sha256, and hold the Arrow schema that layout gives; no frame
    may appear twice. Problems are one TritoolError naming the file."""

    def __init__(self, root: str | Path, scenes: list[str] | None = None, verify: bool = True):
        self.root = Path(root)
        p = self.root / TOKENS_MANIFEST
        if not p.exists():
            raise TritoolError("no tokens_manifest.json (not a token export, or export did not finish)", self.root)
        self.manifest = read_manifest(p, TOKENS_FORMAT, TOKENS_VERSION, SCHEMA_FILE, kind="token shard")
        self.layout = self.manifest["layout"]
        self.mode = self.manifest["mode"]
        layout = TokenLayout(tuple(self.layout["grid"]), tuple(self.layout["patch"]), self.layout["halfplane"],
                             self.layout["channels"])
        if [list(t) for t in layout.table()] != self.layout["tokens"] or layout.counts() != self.layout["counts"]:
            raise TritoolError("layout's tokens or counts are not those of its grid, patch and halfplane", p)
        traj = self.manifest["trajectory"]
        self._schema = token_schema(layout, self.mode, "float32" if self.manifest["dtype"] == "float32" else "float16",
                                    traj["past_steps"] + 1 + traj["future_steps"])
        self.verify = verify
        self._real_root = os.path.realpath(self.root)
        self.positions = torch.tensor(
            [(PLANES.index(pl), r, c) for pl, r, c in self.layout["tokens"]], dtype=torch.long)
        self._readers: dict[int, pa.ipc.RecordBatchFileReader] = {}
        rows = []
        for i in range(len(self.manifest["shards"])):
            r = self._reader(i)
            try:
                for b in range(r.num_record_batches):
                    batch = r.get_batch(b).select(["scene", "frame_index"])
                    rows.append(RowRef(i, b, batch.column(0)[0].as_py(), batch.column(1)[0].as_py()))
            except (pa.ArrowException, UnicodeDecodeError, ValueError, OSError) as e:
                raise TritoolError(f"cannot read token shard ({type(e).__name__}: {str(e)[:160]})",
                                   self.root / self.manifest["shards"][i]["file"]) from None
        unique_rows(rows, p)
        self.refs = [(r.shard, r.batch) for r in rows if scenes is None or r.scene in scenes]

    def _reader(self, i: int):
        if i not in self._readers:
            entry = self.manifest["shards"][i]
            path = self.root / entry["file"]
            problem = shard_file_problem(self._real_root, path, entry, verify=self.verify)
            if problem is not None:
                raise TritoolError(problem.replace("shard", "token shard", 1), path)
            try:
                reader = pa.ipc.open_file(pa.memory_map(str(path)))
                same = reader.schema.equals(self._schema, check_metadata=True)
            except (pa.ArrowException, OSError, UnicodeDecodeError, ValueError) as e:
                raise TritoolError(f"cannot open token shard ({type(e).__name__}: {e})", path) from None
            if not same:
                raise TritoolError("token shard's Arrow schema is not the one its manifest's layout, mode and dtype "
                                   "give (corrupt, or not this export's)", path)
            self._readers[i] = reader
        return self._readers[i]

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_readers"] = {}
        return d

    def __len__(self):
        return len(self.refs)

    def read_columns(self, k: int, columns: list[str]) -> dict:
        """Some columns of row k (e.g. scene, frame_index, traj_xy, traj_valid), without the tokens."""
        i, b = self.refs[k]
        return self._reader(i).get_batch(b).select(columns).to_pylist()[0]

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
