"""Ray Data readers: frame and token shards as Ray Datasets (`read_shards`, `read_tokens`, `decode_frames`).

Ray is an optional extra (`pip install 'tritool[ray]'`); `ray` is imported only inside functions, here and in
tritool.jobs.ray_units (ingest and export-tokens units as Ray tasks / actors, --engine ray), and every entry
point fails in one line naming the extra when it is missing (`require_ray`).
"""

from __future__ import annotations

from tritool.errors import TritoolError

EXTRA = "pip install 'tritool[ray]'"


def require_ray(what: str = "--engine ray"):
    """The `ray` module, or one TritoolError naming the extra that installs it."""
    try:
        import ray
        import ray.data  # noqa: F401  (the [data] part of the extra: readers, and ingest's pandas-free path)
    except ImportError as e:
        raise TritoolError(f"{what} needs Ray, an optional extra: {EXTRA} (missing: {e.name or e})") from None
    return ray


from tritool.ray.datasets import decode_frames, read_shards, read_tokens  # noqa: E402  (import ray lazily)

__all__ = ["EXTRA", "require_ray", "read_shards", "read_tokens", "decode_frames"]
