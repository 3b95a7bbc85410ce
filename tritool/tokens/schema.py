"""Token shards' format: its name and version, the manifest's file name and JSON schema, and the Arrow
schema of a token row. What the exporter writes (tritool.jobs.export_tokens) and the reader checks
(tritool.tokens.reader) are defined here once."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from tritool.model.triplane import PLANES

TOKENS_FORMAT = "tritool-tokens"
TOKENS_VERSION = 1
TOKENS_MANIFEST = "tokens_manifest.json"
SCHEMA_FILE = Path(__file__).with_name("tokens_manifest.schema.json")  # = schemas/tokens_manifest.schema.json (tested)


def token_schema(layout, mode: str, dtype: str, steps: int) -> pa.Schema:
    value = pa.float16() if dtype == "float16" else pa.float32()
    fields = [
        pa.field("scene", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("T_world_ego", pa.list_(pa.float64(), 16), nullable=False),
        pa.field("cameras", pa.list_(pa.string()), nullable=False),
    ]
    counts = layout.counts()
    for p in PLANES:
        if mode == "continuous":
            fields.append(pa.field(f"tokens_{p}", pa.list_(value, counts[p] * layout.feature_dim(p)), nullable=False))
        else:
            _, _, _, pi, pj = layout.plane(p)
            fields.append(pa.field(f"codes_{p}", pa.list_(pa.int32(), counts[p] * pi * pj), nullable=False))
    fields += [
        pa.field("traj_xy", pa.list_(pa.float64(), 2 * steps), nullable=False),
        pa.field("traj_yaw", pa.list_(pa.float64(), steps), nullable=False),
        pa.field("traj_valid", pa.list_(pa.bool_(), steps), nullable=False),
    ]
    return pa.schema(fields, metadata={"format": TOKENS_FORMAT, "format_version": str(TOKENS_VERSION)})
