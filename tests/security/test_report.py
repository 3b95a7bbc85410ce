"""eval-recon --report with hostile scene names: files stay inside the report folder, the HTML shows names as
text (issue 15 items 4 and 5)."""

from __future__ import annotations

import html.parser
import urllib.parse
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from tests.security.conftest import XSS
from tritool.cli.app import app
from tritool.metrics.report import write_report


class PageParser(html.parser.HTMLParser):
    """Every tag's attributes and the page's text, as a browser would read them."""

    def __init__(self):
        super().__init__()
        self.attrs: list[tuple[str, str, str | None]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.attrs += [(tag, k, v) for k, v in attrs]

    def handle_data(self, data):
        self.text.append(data)


def parse(page: str) -> PageParser:
    p = PageParser()
    p.feed(page)
    p.close()
    return p


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def _picture(scene: str) -> dict:
    rng = np.random.default_rng(0)
    return {"scene": scene, "frame_index": 3, "cam_set": "1", "resolution": "4x6", "cams": ["CAM_FRONT"],
            "gt": np.zeros((1, 3, 4, 6)), "pred": np.zeros((1, 3, 4, 6)), "depth": np.ones((1, 4, 6)),
            "planes": [rng.random((3, 4, 4)), rng.random((3, 4, 2)), rng.random((3, 4, 2))]}


RESULT = {"summary": [], "split": "val", "scenes": ["s"], "frames": 1, "checkpoint": "/r/model.pt",
          "checkpoint_sha256": "0" * 64, "tritool_version": "0", "metric_settings": {"psnr": "p", "ssim": "s"}}


def test_report_file_names_stay_inside_the_report_folder(tmp_path):
    """`../../escape` wrote tmp/a/escape_*.png and `/abs/path` wrote into /abs/ (here: tmp/abs/); now each
    picture is two files directly in the report folder, names through the ingest safe-name rule."""
    report = tmp_path / "a" / "b" / "report"
    scenes = ["../../escape", str(tmp_path / "abs" / "path"), XSS, "synth-0002"]
    write_report(RESULT, [_picture(s) for s in scenes], report)
    files = _files(tmp_path)
    assert all(p.parent == report for p in files), sorted(map(str, files))
    assert len(files) == 2 * len(scenes) + 1  # grid + PCA per picture (all distinct), index.html
    assert (report / "synth-0002_0003_cams1_4x6_grid.png").is_file()  # safe names stay as they were
    assert not [p for p in files if p.name.startswith(".")]


def test_report_html_shows_names_as_text(tmp_path):
    """A scene named x' onerror='alert(1) became an onerror attribute of the <img>; now no attribute starts
    with "on", the page's text shows the literal name, and every <img> points at a file in the folder."""
    report = tmp_path / "rep"
    result = {**RESULT, "scenes": [XSS], "split": "<b>val</b>",
              "summary": [{"cam_set": "<script>x</script>", "resolution": "4x6", "method": "triplane",
                           "psnr_mean": 20.0, "psnr_std": 0.0, "ssim_mean": 0.5, "ssim_std": 0.0, "frames": 1}]}
    pic = {**_picture(XSS), "cams": ["CAM_<i>FRONT</i>"]}
    page = parse(write_report(result, [pic], report).read_text())
    assert not [a for a in page.attrs if a[1].lower().startswith("on")], page.attrs
    text = "".join(page.text)
    assert f"{XSS} frame 3" in text and "scenes " + XSS in text
    assert "<script>x</script>" in text and "CAM_<i>FRONT</i>" in text and "'<b>val</b>'" in text
    srcs = [v for tag, k, v in page.attrs if tag == "img" and k == "src"]
    assert len(srcs) == 2 and all((report / urllib.parse.unquote(s)).is_file() for s in srcs)


def test_eval_recon_report_with_hostile_scene_names(hostile_run):
    root, shards, run = hostile_run
    before = _files(root)
    report = root / "out" / "x" / "report"
    res = CliRunner().invoke(app, ["eval-recon", str(run), "--data", str(shards), "--cams", "1", "--split", "val",
                                   "--out", str(root / "out" / "x" / "eval"), "--report", str(report)])
    assert res.exit_code == 0, res.output
    new = _files(root) - before
    assert new and all(report in p.parents or (root / "out" / "x" / "eval") in p.parents for p in new), new
    assert len(list(report.glob("*.png"))) == 10  # five held-out scenes, one frame each, grid + PCA
    page = parse((report / "index.html").read_text())
    assert not [a for a in page.attrs if a[1].lower().startswith("on")]
    assert XSS in "".join(page.text)
