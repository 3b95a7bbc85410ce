"""Two tritool processes never write into one output folder at once (issue 15 item 11).

Before: `ingest --part 1/2` and `ingest --part 2/2` run at the same time into one --out both exited 0, and the
manifest listed half the scenes (the one written last)."""

import os
import subprocess
import sys

from tests.data.fixtures import FakeSource
from tritool.jobs.ingest import IngestOptions, ingest


def _hold_lock(folder):
    """A second process that holds the folder's lock (as a running ingest does) until killed."""
    code = ("import sys, time; from tritool.atomic import lock_folder\n"
            "with lock_folder(sys.argv[1]):\n    print('locked', flush=True); time.sleep(120)\n")
    p = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_second_ingest_into_a_locked_out_is_one_line(repo_root, tmp_path):
    out = tmp_path / "X"
    out.mkdir()
    holder = _hold_lock(out)
    try:
        cmd = [sys.executable, "-m", "tritool", "ingest", str(repo_root / "sample_data" / "nuscenes"), "--out",
               str(out), "--part", "2/2"]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "300"})
        assert res.returncode == 2, res.stdout + res.stderr
        errors = [l for l in res.stderr.splitlines() if l.startswith("error:")]
        assert errors == [f"error: {out}: another tritool process is writing to this output folder (it holds "
                          ".tritool-lock); wait for it to finish or use another folder"], res.stderr
        assert sorted(p.name for p in out.iterdir()) == [".tritool-lock"]  # it wrote nothing
    finally:
        holder.kill()
        holder.wait()
    # the lock went with the process that held it: the next run goes ahead
    assert ingest(FakeSource(scenes=("a",)), out, IngestOptions(command="t"))["units"] == ["a"]


def test_export_tokens_takes_the_lock_too(tmp_path):
    from typer.testing import CliRunner

    from tritool.cli.app import app

    out = tmp_path / "tok"
    out.mkdir()
    holder = _hold_lock(out)
    try:
        res = CliRunner().invoke(app, ["export-tokens", str(tmp_path / "run"), "--data", str(tmp_path / "d"),
                                       "--out", str(out)])
        assert res.exit_code == 2 and "another tritool process is writing to this output folder" in res.output
    finally:
        holder.kill()
        holder.wait()
