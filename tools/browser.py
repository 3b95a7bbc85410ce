"""Screenshots of a page in headless Chromium (the web viewer test and the README picture). A tool of this
repository, not of the library: nothing in tritool imports it.

Chromium runs headless, sandbox off (root in containers), no GPU: WebGL through SwiftShader, the software
rasteriser Chromium bundles; no background networking, component updates, first-run, or sync, and a fresh
profile folder per run. It is driven over the DevTools protocol on a pipe (--remote-debugging-pipe: JSON
messages separated by NUL on file descriptors 3 and 4), so no port is opened and no client library is needed.
Debian: `apt-get install chromium`.

    python tools/browser.py URL OUT.png [--wait-s 20]   (or python -m tools.browser from the repository root)
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import fcntl
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--use-gl=angle", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
         "--no-first-run", "--disable-sync", "--disable-extensions", "--mute-audio", "--hide-scrollbars")
WEBGL_PROBE = ("(() => { const g = document.createElement('canvas').getContext('webgl2'); "
               "return g ? String(g.getParameter(g.RENDERER)) : ''; })()")


def find_browser() -> str | None:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    """One headless Chromium with one page, driven over the DevTools pipe."""

    def __init__(self, executable: str | None = None, size: tuple[int, int] = (1600, 900)):
        exe = executable or find_browser()
        if exe is None:
            raise FileNotFoundError("no Chromium found (Debian: apt-get install chromium)")
        self.profile = tempfile.mkdtemp(prefix="tritool-chromium-")
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()

        def child_fds():  # in the child, before it closes every descriptor but 3 and 4
            r, w = fcntl.fcntl(to_browser_r, fcntl.F_DUPFD, 10), fcntl.fcntl(from_browser_w, fcntl.F_DUPFD, 10)
            os.dup2(r, 3)  # via high numbers: either pipe end may itself be 3 or 4
            os.dup2(w, 4)

        self.proc = subprocess.Popen(
            [exe, *FLAGS, f"--user-data-dir={self.profile}", f"--window-size={size[0]},{size[1]}",
             "--remote-debugging-pipe", "about:blank"],
            pass_fds=(3, 4), preexec_fn=child_fds, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True)  # its helper processes: one group to end
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buf = b""
        self._id = 0
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.call("Page.enable", session=True)
        self.call("Emulation.setDeviceMetricsOverride", {"width": size[0], "height": size[1], "deviceScaleFactor": 1,
                                                         "mobile": False}, session=True)  # the page, not the window

    def call(self, method: str, params: dict | None = None, session: bool = False, timeout_s: float = 60.0) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            if time.monotonic() > deadline:
                raise TimeoutError(f"{method}: no reply in {timeout_s:g} s")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise RuntimeError(f"{method}: the browser closed its pipe (exit code {self.proc.poll()})")
            self._buf += chunk

    def goto(self, url: str) -> None:
        self.call("Page.navigate", {"url": url}, session=True)

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True},
                         session=True)["result"].get("value")

    def webgl_renderer(self) -> str:
        """The WebGL2 renderer string ('' where the page cannot get a WebGL2 context)."""
        return self.evaluate(WEBGL_PROBE) or ""

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"}, session=True)["data"])

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout_s=10)
        except Exception:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            pass
        with contextlib.suppress(ProcessLookupError):  # whatever of the group is left (renderer, GPU process)
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        for fd in (self._to_browser, self._from_browser):
            try:
                os.close(fd)
            except OSError:
                pass
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def decode_png(data: bytes) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def screenshot_when(browser: Browser, url: str, ready: Callable[[np.ndarray], bool], timeout_s: float = 60.0,
                    every_s: float = 1.0) -> tuple[bytes, bool, float]:
    """Open `url` and take screenshots until `ready(rgb (H, W, 3))` holds or `timeout_s` passes:
    (the last PNG, whether it was ready, seconds waited)."""
    browser.goto(url)
    t0 = time.monotonic()
    png = b""
    while True:
        time.sleep(every_s)
        try:
            png = browser.screenshot()
        except RuntimeError as e:  # the page is between documents while the navigation commits
            if "Not attached" not in str(e) or time.monotonic() - t0 > timeout_s:
                raise
            continue
        if ready(decode_png(png)):
            return png, True, time.monotonic() - t0
        if time.monotonic() - t0 > timeout_s:
            return png, False, time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("url")
    ap.add_argument("out", type=Path)
    ap.add_argument("--wait-s", type=float, default=20.0, help="seconds to let the page draw before the screenshot")
    ap.add_argument("--size", default="1600x900", help="window WxH")
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.lower().split("x"))
    with Browser(size=(w, h)) as b:
        b.goto(a.url)
        time.sleep(a.wait_s)
        a.out.write_bytes(b.screenshot())
        print(f"{a.out} (WebGL: {b.webgl_renderer() or 'none'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
