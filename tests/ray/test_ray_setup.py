"""Without Ray, --engine ray is one line naming the extra (no cluster needed)."""

from __future__ import annotations

import sys

from typer.testing import CliRunner

from tritool.cli.app import app


def test_engine_ray_without_ray_names_the_extra(monkeypatch, repo_root, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    out = tmp_path / "o"
    r = CliRunner().invoke(app, ["ingest", str(repo_root / "sample_data" / "mcap"), "--out", str(out),
                                 "--engine", "ray"])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert lines == ["error: --engine ray needs Ray, an optional extra: pip install 'tritool[ray]' (missing: ray)"]
    assert not out.exists()


def test_cluster_address_needs_absolute_paths(tmp_path):
    """On a cluster the workers do not run in this folder: relative paths are refused before anything starts."""
    r = CliRunner().invoke(app, ["ingest", "sample_data/nuscenes", "--out", str(tmp_path / "o"), "--engine", "ray",
                                 "--ray-address", "auto"])
    assert r.exit_code == 2 and "give absolute paths" in r.output and "SOURCE sample_data/nuscenes" in r.output
    assert not (tmp_path / "o").exists()
