"""The static export really draws in a browser: headless Chromium (software WebGL) screenshot."""
import os
import subprocess

import numpy as np
import pytest
from test_viewer import toy_recording

from minimotovla.utils import outputs_root
from minimotovla.viewer.export import save_html
from minimotovla.viewer.recording import COLORS
from minimotovla.viewer.screenshot import color_fraction, find_browser, not_blank, read_png, screenshot

MAGENTA = COLORS["lifted metric"]  # the lifted cloud's colour, used nowhere else in the toy scene


def _shows_points(img) -> bool:
    return color_fraction(img, MAGENTA, tol=30) > 3e-4


@pytest.mark.skipif(find_browser() is None, reason="chromium is not installed (`make browser` installs it with apt)")
def test_screenshot_of_the_export_shows_the_point_cloud(tmp_path):
    # no caption: its colour swatches must not be what the colour check finds
    html = save_html(toy_recording(T=8), tmp_path / "toy_scene.html", caption=False)
    png = outputs_root() / "viewer" / "test_screenshot.png"
    # ready once the points are drawn in their true colour (i.e. after the client's fade-in)
    screenshot(html, png, size=(480, 360), ready=_shows_points, timeout=240, poll=1.0, settle=0.5)
    img = read_png(png)
    assert img.shape == (360, 480, 3)
    assert not_blank(img)
    assert _shows_points(img), "the lifted point cloud's colour is not on screen"
    # the scene is drawn too: the wooden table (warm: R > G > B) covers much of the view, the red cube some
    r, g, b = np.moveaxis(img.astype(int), -1, 0)
    assert ((r > g + 15) & (g > b + 15) & (g > 100)).mean() > 0.1
    assert ((r > 180) & (g < 70) & (b < 70)).mean() > 1e-3
    leftover = subprocess.run(["pgrep", "-f", "minimotovla-chromium-"], capture_output=True, text=True).stdout.split()
    assert [p for p in leftover if int(p) != os.getpid()] == [], "a Chromium process was left behind"


def test_blank_detection():
    white = np.full((100, 100, 3), 255, np.uint8)
    assert not not_blank(white)
    white[10:60, 10:60] = (200, 0, 0)
    assert not_blank(white) and color_fraction(white, (200, 0, 0)) == pytest.approx(0.25)
