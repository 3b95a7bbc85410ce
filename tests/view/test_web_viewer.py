"""The web viewer on loopback shows the recording: headless Chromium (software WebGL) opens `tritool view
--serve`'s address and a screenshot has each camera's colour in its own row on the right, top to bottom in rig
order (not a blank page, the loading screen or a WebGL error). Skipped, with the reason, where Chromium or
WebGL2 is missing (Debian: `apt-get install chromium`). The slowest test here (~10-25 s: the viewer's WASM
compiles in software)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.view.conftest import CAMS, COLOURS
from tritool.cli.app import app
from tools.browser import Browser, find_browser, screenshot_when
from tritool.view.viewer import LOOPBACK, serve

SIZE = (1600, 900)


def camera_rows(rgb: np.ndarray) -> dict[str, tuple[int, float]]:
    """Per camera: (pixels of its colour, their mean row) in the right 40% of the screenshot (the image rows)."""
    right = rgb[:, int(0.6 * rgb.shape[1]):].astype(int)
    out = {}
    for cam, colour in COLOURS.items():
        mask = np.abs(right - np.array(colour)).max(axis=2) <= 12
        ys = np.nonzero(mask)[0]
        out[cam] = (int(mask.sum()), float(ys.mean()) if ys.size else -1.0)
    return out


def shows_cameras(rgb: np.ndarray) -> bool:
    rows = camera_rows(rgb)
    ys = [rows[c][1] for c in CAMS]
    return all(rows[c][0] >= 2000 for c in CAMS) and ys == sorted(ys)


def test_web_viewer_shows_the_recording(colour_shards, tmp_path):
    exe = find_browser()
    if exe is None:
        pytest.skip("no Chromium for the web viewer screenshot (Debian: apt-get install chromium)")
    rrd = tmp_path / "rig.rrd"
    res = CliRunner().invoke(app, ["view", str(colour_shards), "--scenes", "c", "--out", str(rrd)])
    assert res.exit_code == 0, res.output
    home = tmp_path / "home"  # rerun's config / analytics state stays out of the real home
    env = dict(os.environ, HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"), XDG_DATA_HOME=str(home / ".local"),
               XDG_CACHE_HOME=str(home / ".cache"))
    with open(tmp_path / "rerun.log", "wb") as log:
        served = serve(rrd, env=env, log=log)
        try:
            assert served.url.startswith(f"http://{LOOPBACK}:")
            with Browser(exe, size=SIZE) as b:
                if not b.webgl_renderer():
                    pytest.skip("headless Chromium has no WebGL2 here (SwiftShader missing?)")
                png, ready, waited = screenshot_when(b, served.url, shows_cameras, timeout_s=120)
        finally:
            served.stop()
    (tmp_path / "screenshot.png").write_bytes(png)
    from tools.browser import decode_png

    rgb = decode_png(png)
    assert rgb.shape[:2] == (SIZE[1], SIZE[0])
    assert ready, f"after {waited:.0f} s the page shows {camera_rows(rgb)} (screenshot {tmp_path / 'screenshot.png'})"


def test_serve_prints_a_loopback_address_and_ctrl_c_stops_the_server(colour_shards, tmp_path):
    import signal
    import socket
    import subprocess
    import sys
    import urllib.request

    home = tmp_path / "home"
    env = dict(os.environ, HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"), XDG_DATA_HOME=str(home / ".local"))
    def default_sigint():  # as in a terminal: an ignored SIGINT (inherited from the test runner) would stay ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen([sys.executable, "-m", "tritool", "view", str(colour_shards), "--scenes", "c", "--frames",
                             "0:1", "--out", str(tmp_path / "s.rrd"), "--serve"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env, text=True, preexec_fn=default_sigint)
    port = None
    try:
        url = proc.stdout.readline().strip()  # the one stdout line; the rest goes to stderr
        assert url.startswith(f"http://{LOOPBACK}:") and "rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in url, url
        page = urllib.request.urlopen(url.split("?")[0], timeout=30).read().decode("utf-8", "replace")
        assert "rerun" in page.lower()  # the wheel's own web viewer, served offline
        port = int(url.split(":")[2].split("/")[0])
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 130
    finally:
        if proc.poll() is None:
            proc.terminate()  # SIGTERM: tritool stops the server, then exits 143
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    with socket.socket() as s:
        assert s.connect_ex((LOOPBACK, port)) != 0  # the server went with it
    assert (tmp_path / "s.rrd").stat().st_size > 0


def test_serve_is_stopped_by_sigterm_too(colour_shards, tmp_path):
    import signal
    import socket
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "tritool", "view", str(colour_shards), "--scenes", "c", "--frames",
                             "0:1", "--out", str(tmp_path / "s.rrd"), "--serve"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True,
                            env=dict(os.environ, HOME=str(tmp_path), XDG_DATA_HOME=str(tmp_path)))
    try:
        url = proc.stdout.readline().strip()
        port = int(url.split(":")[2].split("/")[0])
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 128 + signal.SIGTERM
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with socket.socket() as s:
        assert s.connect_ex((LOOPBACK, port)) != 0
