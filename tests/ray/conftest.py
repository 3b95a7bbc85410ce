"""One real local Ray cluster for the tests of this folder (`ray.init(num_cpus=2)`): starting one costs ~5-9 s on
this 2-core machine, so every Ray test shares it (Ray's testing tips: fixed resources, a shared cluster). Package
scope: it is shut down once tests/ray is done, not left running beside the rest of the suite."""

from __future__ import annotations

import logging
import os

import pytest

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="package")
def ray_cluster():
    """The `ray` module with a local cluster of 2 CPUs started. Without Ray installed these tests skip, unless
    TRITOOL_REQUIRE_RAY=1 (make test sets it, having installed the extra), where that is a failure."""
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError:
        if os.environ.get("TRITOOL_REQUIRE_RAY") == "1":
            pytest.fail("TRITOOL_REQUIRE_RAY=1 but Ray is not installed (pip install 'tritool[ray]')")
        pytest.skip("Ray is not installed (pip install 'tritool[ray]'; make test installs it)")
    # Ray's worker processes import tritool and the tests' helpers (FakeSource) from this checkout.
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=200 << 20,
             logging_level="warning")
    ray.data.DataContext.get_current().enable_progress_bars = False
    for name in ("ray", "ray.data"):  # Ray Data logs every pipeline's plan and metrics at INFO / DEBUG
        logging.getLogger(name).setLevel(logging.WARNING)
    yield ray
    ray.shutdown()
