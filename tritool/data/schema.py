"""The Arrow schema of tritool frame shards (format version below; `schemas/` holds the same, tested equal).

One row per multi-camera frame. Matrices are row-major float64 fixed-size lists (16 for 4x4, 9 for 3x3),
so pyarrow/DuckDB/polars read them without tritool. `FrameShardWriter` writes them (tritool.store's
ShardWriter with this schema and row codec).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from tritool.data.frame import CameraImage, Frame
from tritool.store.writer import DEFAULT_MAX_SHARD_BYTES, ShardWriter

FORMAT_NAME = "tritool-frames"
FORMAT_VERSION = 1

MAT4 = pa.list_(pa.float64(), 16)
MAT3 = pa.list_(pa.float64(), 9)

CAMERA_STRUCT = pa.struct(
    [
        pa.field("name", pa.string(), nullable=False),
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("image", pa.binary(), nullable=False),
        pa.field("image_format", pa.string(), nullable=False),
        pa.field("width", pa.int32(), nullable=False),
        pa.field("height", pa.int32(), nullable=False),
        pa.field("K", MAT3, nullable=False),
        pa.field("distortion_model", pa.string(), nullable=False),
        pa.field("distortion", pa.list_(pa.float64()), nullable=False),
        pa.field("T_ego_cam", MAT4, nullable=False),
        pa.field("T_world_ego", MAT4, nullable=True),
        pa.field("depth", pa.binary(), nullable=True),
        pa.field("depth_scale", pa.float32(), nullable=False),
        pa.field("extra_json", pa.string(), nullable=False),
    ]
)

FRAME_SCHEMA = pa.schema(
    [
        pa.field("scene", pa.string(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("T_world_ego", MAT4, nullable=False),
        pa.field("cameras", pa.list_(pa.field("item", CAMERA_STRUCT, nullable=False)), nullable=False),
    ],
    metadata={"format": FORMAT_NAME, "format_version": str(FORMAT_VERSION)},
)


def _field_json(f: pa.Field) -> dict:
    t = f.type
    d: dict = {"name": f.name, "nullable": f.nullable}
    if pa.types.is_struct(t):
        d["type"] = "struct"
        d["fields"] = [_field_json(t.field(i)) for i in range(t.num_fields)]
    elif pa.types.is_fixed_size_list(t):
        d["type"] = f"fixed_size_list[{t.list_size}]"
        d["item"] = _field_json(t.value_field)
    elif pa.types.is_list(t):
        d["type"] = "list"
        d["item"] = _field_json(t.value_field)
    else:
        d["type"] = str(t)
    return d


def schema_as_json(schema: pa.Schema = FRAME_SCHEMA) -> dict:
    """Readable, complete form of the schema, as committed in schemas/frames.schema.json."""
    return {
        "metadata": {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()},
        "fields": [_field_json(f) for f in schema],
    }


def _mat(a, n: int) -> list[float]:
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.size != n:
        raise ValueError(f"expected {n} values, got {a.size}")
    return a.tolist()


def frame_to_row(frame: Frame) -> dict:
    return {
        "scene": frame.scene,
        "frame_index": int(frame.frame_index),
        "timestamp_ns": int(frame.timestamp_ns),
        "T_world_ego": _mat(frame.T_world_ego, 16),
        "cameras": [
            {
                "name": c.name,
                "timestamp_ns": int(c.timestamp_ns),
                "image": bytes(c.image_bytes),
                "image_format": c.image_format,
                "width": int(c.width),
                "height": int(c.height),
                "K": _mat(c.K, 9),
                "distortion_model": c.distortion_model,
                "distortion": np.asarray(c.distortion, dtype=np.float64).reshape(-1).tolist(),
                "T_ego_cam": _mat(c.T_ego_cam, 16),
                "T_world_ego": None if c.T_world_ego is None else _mat(c.T_world_ego, 16),
                "depth": c.depth_bytes,
                "depth_scale": float(c.depth_scale),
                "extra_json": c.extra_json,
            }
            for c in frame.cameras
        ],
    }


def row_to_frame(row: dict, source_ref: str = "") -> Frame:
    cams = [
        CameraImage(
            name=c["name"],
            timestamp_ns=c["timestamp_ns"],
            image_bytes=c["image"],
            image_format=c["image_format"],
            width=c["width"],
            height=c["height"],
            K=np.asarray(c["K"], dtype=np.float64).reshape(3, 3),
            T_ego_cam=np.asarray(c["T_ego_cam"], dtype=np.float64).reshape(4, 4),
            distortion_model=c["distortion_model"],
            distortion=np.asarray(c["distortion"], dtype=np.float64),
            T_world_ego=None if c["T_world_ego"] is None else np.asarray(c["T_world_ego"]).reshape(4, 4),
            depth_bytes=c["depth"],
            depth_scale=c["depth_scale"],
            extra_json=c["extra_json"],
        )
        for c in row["cameras"]
    ]
    return Frame(
        scene=row["scene"],
        frame_index=row["frame_index"],
        timestamp_ns=row["timestamp_ns"],
        T_world_ego=np.asarray(row["T_world_ego"], dtype=np.float64).reshape(4, 4),
        cameras=cams,
        source_ref=source_ref,
    )


class FrameShardWriter(ShardWriter):
    """ShardWriter of frame shards: FRAME_SCHEMA rows from Frame records (frame_to_row)."""

    def __init__(self, out_dir, unit: str, max_bytes: int = DEFAULT_MAX_SHARD_BYTES, max_pending_bytes: int = 8 << 20):
        super().__init__(out_dir, unit, max_bytes, schema=FRAME_SCHEMA, to_row=frame_to_row,
                         max_pending_bytes=max_pending_bytes)
