"""What an evaluation allocates is bounded before any of it is allocated (issue 22 item 10).

Before: `eval-recon --resolution 100000x100000` was a cv2.error traceback after asking for 30 GB. Now the
request's arrays (pixels x cameras x bytes per pixel: engine/evaluate.py BYTES_PER_*) are summed first and a
request over the machine's memory is refused in one line with the size it would need."""

import re

import pytest
from typer.testing import CliRunner

from tests.engine_fixtures import tiny_run_on_three_scenes
from tritool.cli.app import app
from tritool.engine import eval_memory as ev
from tritool.errors import TritoolError

runner = CliRunner()


@pytest.fixture(scope="module")
def run_and_shards(tmp_path_factory):
    return tiny_run_on_three_scenes(tmp_path_factory)


def test_the_bound_by_hand():
    # two cameras scored at 100x200 and 16x24 (the encoder size), one loader worker, 3 frames, no report
    need = ev.eval_memory_bytes([(100, 200), (16, 24)], (16, 24), [("2", ["A", "B"]), ("1", ["A"])], 2, 3, 1, False)
    loaded = (16 * 24 + 100 * 200) * 2 * 12 * (1 + 1 * 4)
    render = 100 * 200 * (2 * 84 + 180)
    assert ev.BYTES_PER_CAMERA_PIXEL == 84 and ev.BYTES_PER_SCORED_PIXEL == 180
    assert need == loaded + render
    with_report = ev.eval_memory_bytes([(100, 200), (16, 24)], (16, 24), [("2", ["A", "B"]), ("1", ["A"])], 2, 3,
                                       1, True)
    assert with_report - need == 3 * (2 + 1) * (100 * 200 + 16 * 24) * 28


def test_a_request_over_the_limit_is_one_line_with_its_size():
    cams = [("7", list("ABCDEFG"))]
    need = ev.eval_memory_bytes([(1000, 1000)], (16, 24), cams, 7, 1, 0, False)
    ev.check_eval_memory([(1000, 1000)], (16, 24), cams, 7, 1, 0, False, limit=need)  # fits exactly
    with pytest.raises(TritoolError, match=re.escape(f"--resolution 1000x1000 with 7 camera(s) would need about "
                                                     f"{need / 1e9:.1f} GB")):
        ev.check_eval_memory([(1000, 1000)], (16, 24), cams, 7, 1, 0, False, limit=need - 1)
    with pytest.raises(TritoolError, match="more than OpenCV's limit"):
        ev.check_eval_memory([(30000, 30000)], (16, 24), [("1", ["A"])], 1, 1, 0, False, limit=1 << 60)


@pytest.mark.parametrize("resolution", ["100000x100000", "20000x40000"])
def test_eval_recon_refuses_a_resolution_that_cannot_fit(run_and_shards, tmp_path, resolution):
    run, shards = run_and_shards
    out, report = tmp_path / "e", tmp_path / "r"
    res = runner.invoke(app, ["eval-recon", str(run), "--data", str(shards), "--resolution", resolution,
                              "--out", str(out), "--report", str(report)])
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert res.exit_code == 2 and len(errors) == 1 and "Traceback" not in res.output, res.output
    assert re.search(rf"--resolution {resolution} with 2 camera\(s\) would need about [\d,.]+ GB .* more than this "
                     r"machine's [\d,.]+ GB of memory", errors[0]), errors[0]
    assert not out.exists() and not report.exists()
