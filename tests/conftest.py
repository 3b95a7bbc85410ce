import os
import sys
from pathlib import Path

import pytest

# One intra-op thread in the tests and every process they start (set before torch loads OpenMP). Their tensors are
# tiny: a second thread only adds a barrier to each op, and on a busy 2-core machine each barrier waits for a time
# slice (measured with one other busy process: a 16-channel 4x6 conv forward + backward 0.19 ms with 1 thread,
# 25.6 ms with 2), which made the suite several times slower under load. A test whose proof needs a multi-threaded
# pool sets OMP_NUM_THREADS for its own subprocess. fit respects it (tritool/engine/threads.py), so no test fit probes.
os.environ["OMP_NUM_THREADS"] = "1"
if "torch" in sys.modules:  # loaded before this file (pytest.main() from a script): the variable came too late
    sys.modules["torch"].set_num_threads(1)

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data (real samples, not ours); skip when a clone has no ../shared beside it."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"{SHARED_DATA} not present (real-data samples live beside the checkout, not in it)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO
