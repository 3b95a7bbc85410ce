"""Shared inputs for the security tests: hostile names, and real tritool outputs (sample shards, a tiny run)
to tamper with."""

from __future__ import annotations

import pytest

from tests.data.fixtures import FakeSource
from tests.engine_fixtures import train_tiny
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.sources import open_source

XSS = "x' onerror='alert(1)"
MARKUP = "[/bold]oops"
ESCAPES = "esc\x1b]0;pwned\x07\x1b[31mred"


@pytest.fixture(scope="session")
def hostile_run(tmp_path_factory):
    """(root, shards, run): held-out scenes named like paths out of a folder, HTML, rich markup and terminal
    escape sequences, and a tiny run trained on scene 'a' (one step)."""
    root = tmp_path_factory.mktemp("hostile")
    abs_scene = str(root / "abs" / "path")
    held_out = ["../../escape", abs_scene, XSS, MARKUP, ESCAPES]
    shards = root / "shards"
    ingest(FakeSource(scenes=("a", *held_out), n=1), shards, IngestOptions(val_scenes=held_out, command="t"))
    return root, shards, train_tiny(shards, root / "run", steps=1)


@pytest.fixture(scope="package")
def sample_shards(repo_root, tmp_path_factory):
    """Two bundled synthetic nuScenes scenes ingested (synth-0001 held out). Tests copy before tampering."""
    shards = tmp_path_factory.mktemp("sec-shards") / "shards"
    ingest(open_source(repo_root / "sample_data" / "nuscenes", "nuscenes", dict(scenes=["synth-0000", "synth-0001"])),
           shards, IngestOptions(val_scenes=["synth-0001"], command="t"))
    return shards


@pytest.fixture(scope="package")
def tiny_run(sample_shards, tmp_path_factory):
    """A tiny model trained 2 steps on the sample shards (two cameras)."""
    return train_tiny(sample_shards, tmp_path_factory.mktemp("sec-run") / "run", steps=2, extra=['train.cams="2"'])
