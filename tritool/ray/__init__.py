"""Ray Data readers: frame and token shards as Ray Datasets (`read_shards`, `read_tokens`, `decode_frames`).

Ray is an optional extra (`pip install 'tritool[ray]'`); `ray` is imported only inside functions, here and in
tritool.jobs.ray_units (ingest and export-tokens units as Ray tasks / actors, --engine ray), and every entry
point fails in one line naming the extra when it is missing (`require_ray`).
"""

from __future__ import annotations

from tritool.ray.datasets import decode_frames, read_shards, read_tokens
from tritool.ray.extra import EXTRA, require_ray

__all__ = ["EXTRA", "require_ray", "read_shards", "read_tokens", "decode_frames"]
