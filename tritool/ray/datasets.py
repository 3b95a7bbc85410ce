"""Frame and token shards as Ray Datasets. Ray Data has readers for Parquet, MCAP and Lance but none for Arrow
IPC files, so this is one: a Datasource with one read task per shard that memory-maps it and hands Ray its
record batches (one row per frame), grouped into blocks of about `block_bytes`.

What the folder's readers check, this one does too, with their functions: the manifest (tritool.data.frame_shards
.read_manifest: JSON, format and version, schema, shard paths inside the folder, nothing listed twice), each
shard's place (inside the folder, symlinks resolved), size and, with `verify` (default on, as ShardSet's),
sha256 (shard_file_problem: in the read task, so the hashing runs on the workers next to the data), and its
Arrow schema against the one the manifest says. Every problem is one TritoolError naming the file.

Decoding goes through the loader's own path (`decode_frames` -> tritool.data.dataset.frame_inputs), e.g.

    import ray, tritool.ray
    ds = tritool.ray.read_shards("runs/shards", split="train")
    frames = ds.map_batches(tritool.ray.decode_frames, batch_format="pyarrow", batch_size=8,
                            fn_kwargs={"cameras": ["CAM_FRONT", "CAM_BACK"], "image_hw": (160, 256)})
    for batch in frames.select_columns(["images", "K", "T_ego_cam"]).iter_torch_batches(batch_size=8):
        ...  # images (B, N, 3, H, W) float32 in [0, 1], K (B, N, 3, 3), T_ego_cam (B, N, 4, 4)

(examples/ray_frames.py is the whole loop.)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.errors import TritoolError
from tritool.ray.extra import require_ray

# A block is what Ray moves between tasks: Ray Data's own default target is 128 MiB; an image column over
# 2 GiB in one block overflows Arrow's 32-bit binary offsets (ray-project/ray#48042).
DEFAULT_BLOCK_BYTES = 128 << 20


def _shard_tables(root: str, entry: dict, schema: pa.Schema, kind: str, verify: bool, scenes: frozenset | None,
                  columns: list[str] | None, block_bytes: int):
    """Read task body: one shard -> Arrow tables of whole frames (about block_bytes each), checked first."""
    import pyarrow.compute as pc

    from tritool.data.frame_shards import shard_file_problem

    path = Path(root) / entry["file"]
    problem = shard_file_problem(os.path.realpath(root), path, entry, verify=verify)
    if problem is not None:
        raise TritoolError(problem.replace("shard", kind, 1), path)
    try:
        reader = pa.ipc.open_file(pa.memory_map(str(path), "r"))
        same = reader.schema.equals(schema, check_metadata=True)
    except (pa.ArrowException, OSError, UnicodeDecodeError, ValueError) as e:
        raise TritoolError(f"cannot open {kind} ({type(e).__name__}: {e})", path) from None
    if not same:
        raise TritoolError(f"{kind}'s Arrow schema is not the one its manifest says (corrupt, or not this folder's)",
                           path)
    batches, size = [], 0

    def block():
        t = pa.Table.from_batches(batches, schema=schema)
        if scenes is not None:  # a shard that also holds scenes of the other split
            t = t.filter(pc.is_in(t.column("scene"), value_set=pa.array(sorted(scenes), pa.string())))
        return t.select(columns) if columns else t

    b = None
    try:
        for b in range(reader.num_record_batches):
            batch = reader.get_batch(b)
            batches.append(batch)
            size += batch.nbytes
            if size >= block_bytes:
                yield block()
                batches, size = [], 0
        if batches:
            yield block()
    except (pa.ArrowException, UnicodeDecodeError, ValueError, OSError) as e:
        raise TritoolError(f"cannot read row ({type(e).__name__}: {str(e)[:160]}); the {kind} is corrupt",
                           f"{path}#row{b}") from None


def _dataset(root: Path, entries: list[tuple[dict, frozenset | None, int | None]], schema: pa.Schema, kind: str,
             verify: bool, columns: list[str] | None, block_bytes: int):
    """A Ray Dataset of the shards `entries` ((manifest entry, scenes to keep or None for all, rows or None))."""
    ray = require_ray("reading shards as a Ray Dataset")
    from ray.data.block import BlockMetadata
    from ray.data.datasource import Datasource, ReadTask

    unknown = [c for c in columns or [] if c not in schema.names]
    if unknown:
        raise TritoolError(f"columns {unknown} are not in the {kind}s (they have {', '.join(schema.names)})", root)
    out_schema = pa.schema([schema.field(c) for c in columns], metadata=schema.metadata) if columns else schema
    root_s = str(root)

    class ArrowShards(Datasource):  # one ReadTask per shard
        def estimate_inmemory_data_size(self):
            return sum(e["bytes"] for e, _, _ in entries)

        def get_read_tasks(self, parallelism, per_task_row_limit=None, data_context=None):
            tasks = []
            for entry, scenes, rows in entries:
                def read(entry=entry, scenes=scenes):
                    return _shard_tables(root_s, entry, schema, kind, verify, scenes, columns, block_bytes)
                meta = BlockMetadata(num_rows=rows, size_bytes=entry["bytes"], exec_stats=None,
                                     input_files=[str(root / entry["file"])])
                tasks.append(ReadTask(read, meta, schema=out_schema, per_task_row_limit=per_task_row_limit))
            return tasks

        def get_name(self):
            return "TritoolShards" if kind == "shard" else "TritoolTokens"

    return ray.data.read_datasource(ArrowShards())


def read_shards(path: str | Path, split: str = "all", columns: Sequence[str] | None = None, verify: bool = True,
                block_bytes: int = DEFAULT_BLOCK_BYTES):
    """A tritool shards folder as a Ray Dataset: one row per frame, the frame shard schema
    (tritool.data.schema.FRAME_SCHEMA: scene, frame_index, timestamp_ns, T_world_ego, cameras[...]) or its
    `columns`; the frames of `split` (all | train | val, as the manifest assigns scenes), in Ray Data's order
    (not the manifest's unless DataContext.get_current().execution_options.preserve_order is set).
    verify: each shard's sha256 against its manifest before its first read (in its read task)."""
    from tritool.data.schema import FRAME_SCHEMA
    from tritool.data.frame_shards import ShardSet

    ds = ShardSet(path, verify=False)  # the manifest, checked; shards are checked in the read tasks
    if split not in ("all", "train", "val"):
        raise TritoolError(f"split must be all, train or val, got {split!r}")
    keep = set(ds.scenes(split))
    if not keep:
        raise TritoolError(f"split {split!r} has no scenes", path)
    entries = []
    for e in ds.manifest["shards"]:
        mine = keep.intersection(e["scenes"])
        if not mine:
            continue
        whole = mine == set(e["scenes"])
        entries.append((e, None if whole else frozenset(mine), e["rows"] if whole else None))
    return _dataset(Path(path), entries, FRAME_SCHEMA, "shard", verify, list(columns) if columns else None,
                    block_bytes)


def read_tokens(path_or_paths: str | Path | Sequence[str | Path], columns: Sequence[str] | None = None,
                verify: bool = True, block_bytes: int = DEFAULT_BLOCK_BYTES):
    """One or more export-tokens folders (e.g. the --part folders, or the --split train and val exports of
    one run) as one Ray Dataset, one row per frame. Each folder is checked as TokenDataset checks it (its
    manifest, layout, shard schema, no frame twice); folders must share one token schema (layout, mode,
    dtype, trajectory steps), checkpoint and source data, and hold disjoint scenes."""
    from tritool.tokens.reader import TokenDataset

    paths = [path_or_paths] if isinstance(path_or_paths, (str, Path)) else list(path_or_paths)
    if not paths:
        raise TritoolError("read_tokens: no folders given")
    parts, schema, first, seen = [], None, None, {}
    for p in paths:
        td = TokenDataset(p, verify=False)  # checks the manifest and every shard's schema; sha256 in the read tasks
        m = td.manifest
        same = {k: m.get(k) for k in ("checkpoint_sha256", "source_manifest_sha256", "cameras")}
        if schema is None:
            schema, first = td._schema, (p, same)
        elif not td._schema.equals(schema, check_metadata=True) or same != first[1]:
            what = "token schema (layout, mode, dtype or trajectory steps)" if not td._schema.equals(schema) else \
                next(k for k in same if same[k] != first[1][k])
            raise TritoolError(f"is not from the same export as {first[0]}: its {what} differs; read them separately",
                               p)
        for s in m["scenes"]:
            if s["name"] in seen:
                raise TritoolError(f"scene {s['name']!r} is in {seen[s['name']]} too: its frames would be read twice",
                                   p)
            seen[s["name"]] = p
        parts.append((Path(p), [(e, None, e["rows"]) for e in m["shards"]]))
    cols = list(columns) if columns else None
    datasets = [_dataset(root, entries, schema, "token shard", verify, cols, block_bytes) for root, entries in parts]
    return datasets[0].union(*datasets[1:]) if len(datasets) > 1 else datasets[0]


def decode_frames(batch: pa.Table, cameras: Sequence[str], image_hw: tuple[int, int] | None,
                  motion_compensation: bool = True, max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS) -> dict:
    """map_batches function (batch_format="pyarrow"): frame rows -> the model's inputs, through the loader's
    own data path (tritool.data.dataset.frame_inputs: reduced JPEG decode, resize, K rescaled, undistortion,
    motion compensation), so a Ray pipeline feeds a model exactly what fit / export-tokens feed it.

    Returns numpy columns: images (B, N, 3, H, W) float32 [0, 1], K (B, N, 3, 3) float32, T_ego_cam (B, N, 4, 4)
    float32 (camera -> reference ego frame), T_world_ego (B, 4, 4) float64, frame_index (B,) int64,
    timestamp_ns (B,) int64, scene (B,) str (select the numeric columns for iter_torch_batches)."""
    from tritool.data.dataset import frame_inputs
    from tritool.data.schema import row_to_frame

    items = []
    for row in batch.to_pylist():
        frame = row_to_frame(row, source_ref=f"scene {row['scene']!r} frame {row['frame_index']}")
        items.append(frame_inputs(frame, list(cameras), None if image_hw is None else tuple(image_hw),
                                  motion_compensation=motion_compensation, max_pixels=max_pixels))
    return {
        "images": np.stack([it["images"].numpy() for it in items]),
        "K": np.stack([it["K"].numpy() for it in items]),
        "T_ego_cam": np.stack([it["T_ego_cam"].numpy() for it in items]),
        "T_world_ego": np.stack([it["T_world_ego"].numpy() for it in items]),
        "frame_index": np.array([it["frame_index"] for it in items], dtype=np.int64),
        "timestamp_ns": np.array([it["timestamp_ns"] for it in items], dtype=np.int64),
        "scene": np.array([it["scene"] for it in items], dtype=object),
    }
