"""Tiny trained runs shared by the eval / export / bench tests (a few CPU seconds each)."""

from __future__ import annotations

from tritool.engine.config import get_fit_preset, override_fit
from tritool.engine.train import fit

TINY = [
    "image_hw=[16,24]", "feat_dim=8", "grid.sx=8", "grid.sy=8", "grid.sz=4",
    "encoder.out_channels=8", "encoder.width=8", "lifting.dim=8", "lifting.heads=2", "lifting.ffn_dim=16",
    "lifting.pillar_points=2", "render.n_samples=8", "render.decoder_hidden=16", "render.background_hidden=8",
    "train.rays_per_step=64", "train.lpips_patches=0", "train.warmup_steps=2", "train.checkpoint_every=5",
    "train.log_every=1",
    # Frames load in the test's own process: several fit tests patch FrameDataset, which DataLoader workers
    # (fresh forkserver processes) would not see. tests/data/test_loader.py runs fit with workers.
    "train.num_workers=0",
]


def tiny_fit_config(steps: int = 4, extra=()):
    return override_fit(get_fit_preset("cpu-small"), TINY + [f"train.steps={steps}", *extra])


def train_tiny(shards, run_dir, steps: int = 4, extra=()):
    fit(shards, run_dir, tiny_fit_config(steps, extra))
    return run_dir


def tiny_run_on_three_scenes(tmp_path_factory, steps: int = 3):
    """Shards of scenes a, b, c (manifest val = c, 2 frames each) and a tiny run trained on a, b: (run, shards)."""
    from tests.data.fixtures import FakeSource
    from tritool.jobs.ingest import IngestOptions, ingest

    shards = tmp_path_factory.mktemp("shards")
    ingest(FakeSource(scenes=("a", "b", "c"), n=2), shards, IngestOptions(val_scenes=["c"], command="t"))
    return train_tiny(shards, tmp_path_factory.mktemp("run") / "r", steps=steps), shards
