"""A PNG of an exported scene, taken by headless Chromium (WebGL in software).

Used by the tests (is the export really drawn, in the layers' colours?) and for
reports. Debian's ``chromium`` package renders WebGL with SwiftShader on a
machine without a GPU; ``make browser`` installs it where apt is usable. The
browser is driven through its DevTools protocol (a WebSocket, with the
``websockets`` package viser already depends on), so we can wait until the
scene is actually drawn. Nothing is fetched from the network: the export is
one self-contained file.
"""
from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from ..utils import atomic_path
from .meshes import ViewerError

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_browser() -> str | None:
    """Path of a Chromium-like browser on PATH, or None."""
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def _launch(browser: str, profile: str) -> subprocess.Popen:
    """Headless Chromium, software WebGL, no network chatter, DevTools on a free port."""
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
             "--disable-background-networking", "--disable-quic", "--no-first-run", "--disable-component-update",
             "--disable-sync", "--disable-extensions", "--hide-scrollbars", f"--user-data-dir={profile}",
             "--remote-debugging-port=0", "--remote-allow-origins=*", "about:blank"]
    return subprocess.Popen([browser, *flags], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)  # its own process group: killed as a whole


def _page_socket(profile: str, deadline: float) -> str:
    """WebSocket URL of the browser's page (Chromium writes its port to DevToolsActivePort)."""
    port_file = Path(profile) / "DevToolsActivePort"
    while time.time() < deadline:
        text = port_file.read_text().split() if port_file.is_file() else []
        if text:
            with urllib.request.urlopen(f"http://127.0.0.1:{int(text[0])}/json/list", timeout=10) as r:
                pages = [t for t in json.load(r) if t.get("type") == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
        time.sleep(0.2)
    raise ViewerError("Chromium did not start its DevTools endpoint in time")


class _DevTools:
    """Just enough of the Chrome DevTools Protocol: send a command, wait for its reply."""

    def __init__(self, url: str):
        from websockets.sync.client import connect  # websockets comes with viser

        self.ws, self.id = connect(url, max_size=None, open_timeout=30), 0

    def __call__(self, method: str, **params) -> dict:
        self.id += 1
        self.ws.send(json.dumps({"id": self.id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=120))
            if msg.get("id") == self.id:
                if "error" in msg:
                    raise ViewerError(f"Chromium {method} failed: {msg['error']}")
                return msg.get("result", {})


def not_blank(img: np.ndarray) -> bool:
    """True once at least 5 % of the view differs from its most common colour (something is drawn)."""
    flat = img[: int(img.shape[0] * 0.85)].reshape(-1, 3)  # above viser's playback bar
    colors, counts = np.unique(flat, axis=0, return_counts=True)
    return float(np.abs(flat.astype(int) - colors[counts.argmax()]).max(-1).__gt__(8).mean()) > 0.05


_HIDE_TOASTS = "document.querySelectorAll('.mantine-Notification-root').forEach(e => e.remove())"


def screenshot(html_path, png_path, size: tuple = (800, 600), ready=not_blank, timeout: float = 180,
               poll: float = 2.0, settle: float = 3.0) -> Path:
    """Open ``html_path`` (or an http URL) in headless Chromium and save a ``size`` (W, H) PNG to ``png_path``
    ``settle`` s after ``ready(image)`` first holds (default: something is drawn), polling every ``poll`` s.

    Software WebGL on a busy CPU can take tens of seconds to draw the first frame,
    hence polling instead of a fixed wait. The browser runs in its own process group
    with a fresh profile; the whole group is killed on return, so nothing is left behind."""
    browser = find_browser()
    if browser is None:
        raise ViewerError("no Chromium found on PATH (install Debian's `chromium`: `make browser`)")
    if str(html_path).startswith(("http://", "https://")):
        url = str(html_path)  # a live viewer page
    else:
        html_path = Path(html_path).resolve()
        if not html_path.is_file():
            raise ViewerError(f"HTML file not found: {html_path}")
        url = html_path.as_uri()
    png_path = Path(png_path)
    deadline = time.time() + timeout
    with tempfile.TemporaryDirectory(prefix="minimotovla-chromium-") as profile:
        proc = _launch(browser, profile)
        try:
            png = _capture_when_ready(_page_socket(profile, deadline), url, size, ready, deadline, poll, settle)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    with atomic_path(png_path) as tmp:
        Path(tmp).write_bytes(png)
    return png_path


def _capture_when_ready(ws_url, url, size, ready, deadline, poll, settle) -> bytes:
    cdp = _DevTools(ws_url)
    try:
        cdp("Emulation.setDeviceMetricsOverride", width=int(size[0]), height=int(size[1]),
            deviceScaleFactor=1, mobile=False)
        cdp("Page.navigate", url=url)
        while time.time() < deadline:
            time.sleep(poll)
            cdp("Runtime.evaluate", expression=_HIDE_TOASTS)
            png = base64.b64decode(cdp("Page.captureScreenshot", format="png")["data"])
            if ready(decode_png(png)):
                time.sleep(settle)  # let the first frames (textures, environment light) finish
                return base64.b64decode(cdp("Page.captureScreenshot", format="png")["data"])
    finally:
        cdp.ws.close()
    raise ViewerError(f"Chromium did not draw {url[:80]} within the timeout (is WebGL available?)")


def decode_png(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of PNG bytes."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ViewerError("not a PNG image")
    return img[..., ::-1].copy()  # BGR -> RGB


def read_png(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of a PNG file."""
    return decode_png(Path(path).read_bytes())


def color_fraction(img: np.ndarray, color, tol: int = 40) -> float:
    """Fraction of pixels within ``tol`` (max abs difference per channel) of ``color``."""
    diff = np.abs(img.astype(int) - np.asarray(color, int)[None, None]).max(-1)
    return float((diff <= tol).mean())
