"""Ray, an optional extra: the one place that says how to install it, and the check every Ray entry point makes."""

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
