"""A loader that overlaps the step: DataLoader workers by default, identical output whatever their number,
one-line errors from inside a worker, and fit's result independent of the worker count."""

import os

import numpy as np
import pytest
import torch

from tests.data.fixtures import FakeSource
from tests.engine_fixtures import tiny_fit_config
from tritool.data.dataset import FrameDataset, FrameLoader, auto_workers, frame_loader
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.engine.train import DistInfo, StepBatchSampler, fit
from tritool.errors import TritoolError


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    ingest(FakeSource(scenes=("a", "b", "c"), n=3), d, IngestOptions(val_scenes=["c"], command="t"))
    return d


def _flat(batch, prefix=""):
    """Every leaf of a (nested) batch as (name, value) pairs, tensors as numpy."""
    out = []
    for k in sorted(batch):
        v = batch[k]
        if isinstance(v, dict):
            out += _flat(v, f"{prefix}{k}.")
        else:
            out.append((prefix + k, v.numpy() if torch.is_tensor(v) else v))
    return out


def _same(a, b):
    fa, fb = _flat(a), _flat(b)
    assert [k for k, _ in fa] == [k for k, _ in fb]
    for (k, x), (_, y) in zip(fa, fb):
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.strides == y.strides and np.array_equal(x, y), k  # layout too
        else:
            assert x == y, k


def test_fit_batches_are_identical_with_0_and_2_workers(shards):
    ds = FrameDataset(shards, split="train", cameras="all", image_hw=(8, 12))
    runs = {}
    for workers in (0, 2):
        sampler = StepBatchSampler(len(ds), 2, seed=3, start=1, steps=7, dist_info=DistInfo())
        loader = FrameLoader(ds, batch_sampler=sampler, workers=workers)
        assert loader.workers == workers
        runs[workers] = list(loader)
    assert len(runs[0]) == 6 and runs[0][0]["images"].shape == (2, 2, 3, 8, 12)
    assert runs[0][0]["images"].is_contiguous()  # channels-last would make convolutions round differently
    assert [b["frame_index"].tolist() for b in runs[0]] != [[0, 1]] * 6  # the sampler's order, not 0, 1, 2...
    for a, b in zip(runs[0], runs[2]):
        _same(a, b)


def test_eval_frames_at_several_sizes_are_identical_with_0_and_2_workers(shards):
    ds = FrameDataset(shards, split="val", cameras="all")
    refs = ds.refs
    out = {w: list(frame_loader(ds.shards, refs, ["CAM_FRONT"], (8, 12), extra_hw=[(16, 24), (4, 6)], workers=w))
           for w in (0, 2)}
    assert [it["frame_index"] for it in out[0]] == [r.frame_index for r in refs]
    assert out[0][0]["extra"]["16x24"]["images"].shape == (1, 3, 16, 24)
    for a, b in zip(out[0], out[2]):
        _same(a, b)


def test_an_error_inside_a_worker_is_the_same_one_line_error(shards):
    """...and the workers stop with it (left to the cyclic garbage collector, they took 5 s each to stop)."""
    import multiprocessing

    ds = FrameDataset(shards, split="train", cameras="all", image_hw=(8, 12), max_pixels=100)
    before = set(multiprocessing.active_children())
    for workers in (0, 2):
        loader = FrameLoader(ds, batch_sampler=StepBatchSampler(len(ds), 1, 0, 0, 2, DistInfo()), workers=workers)
        with pytest.raises(TritoolError) as e:
            next(iter(loader))
        text = str(e.value)
        assert "\n" not in text and "Traceback" not in text
        assert "image is 24x16 (0 MP), over the limit of 0.0001 MP" in text and ".arrow#row" in text
        assert set(multiprocessing.active_children()) == before  # while the loader and the error are still here


def test_automatic_worker_count(monkeypatch):
    for cores, ranks, expect in ((1, 1, 0), (2, 1, 1), (3, 1, 2), (16, 1, 4), (16, 8, 1), (16, 16, 0)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
        monkeypatch.setenv("LOCAL_WORLD_SIZE", str(ranks))
        assert auto_workers() == expect, (cores, ranks)


def test_loader_settings(shards):
    ds = FrameDataset(shards, split="train", cameras="all", image_hw=(8, 12))
    cpu = FrameLoader(ds, workers=2).loader
    assert cpu.num_workers == 2 and cpu.persistent_workers and cpu.prefetch_factor == 4 and not cpu.pin_memory
    assert FrameLoader(ds, workers=1, device="cuda").loader.pin_memory
    assert FrameLoader(ds, workers=0).loader.num_workers == 0
    with pytest.raises(TritoolError, match="--workers -1"):
        FrameLoader(ds, workers=-1)


def test_fit_is_the_same_with_0_and_2_workers(shards, tmp_path):
    """The exact-resume property rests on the data being independent of the loader: same params either way."""
    params = {}
    for w in (0, 2):
        fit(shards, tmp_path / f"w{w}", tiny_fit_config(3, [f"train.num_workers={w}"]))
        params[w] = torch.load(tmp_path / f"w{w}" / "model.pt", map_location="cpu", weights_only=True)["model"]
    for k in params[0]:
        assert torch.equal(params[0][k], params[2][k]), k



HANG_REPRO = """
import sys
import numpy as np, cv2
from tests.data.fixtures import FakeSource
from tritool.data.dataset import FrameDataset, FrameLoader
from tritool.jobs.ingest import IngestOptions, ingest

if __name__ == "__main__":
    ingest(FakeSource(scenes=("a",), n=3), sys.argv[1], IngestOptions(command="t"))
    ds = FrameDataset(sys.argv[1], split="train", cameras="all", image_hw=(8, 12))
    big = np.random.default_rng(0).integers(0, 255, (2000, 2000, 3), dtype=np.uint8)
    for _ in range(10):
        cv2.resize(big, (500, 500), interpolation=cv2.INTER_AREA)  # the parent's OpenCV pool has just run
        assert sum(1 for _ in FrameLoader(ds, batch_sampler=[[0], [1], [2]], workers=2)) == 3
    print("ok")
"""


def test_workers_do_not_inherit_the_callers_thread_pools(tmp_path, repo_root):
    """Workers forked from a process whose OpenCV pool had run hung in their first cv2 call (measured: this
    script never finished with fork); they start from a forkserver instead. A hang, not a timing: 10 loaders
    take a few seconds."""
    import subprocess
    import sys

    (tmp_path / "repro.py").write_text(HANG_REPRO)
    env = {**os.environ, "PYTHONPATH": str(repo_root)}
    p = subprocess.run([sys.executable, str(tmp_path / "repro.py"), str(tmp_path / "shards")], capture_output=True,
                       text=True, timeout=180, env=env, cwd=repo_root)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr[-2000:]
