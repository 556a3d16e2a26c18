"""Live viewing in a real browser: during a synthetic two-node run the recorder serves the
web viewer on 127.0.0.1; headless Chromium (Debian's, driven by Playwright, no browser
download) opens it and a screenshot shows the PES view drawn.

Needs ``apt-get install chromium`` and ``pip install playwright``; skipped otherwise.
The page may reach nothing but 127.0.0.1: every other request is aborted and recorded,
and the test asserts there was none (the recorder's proxy adds a Content-Security-Policy
that keeps the viewer's analytics and web fonts from even being requested)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
_why = None
try:
    import playwright.sync_api  # noqa: F401
except ImportError:
    _why = "playwright for Python is not installed (pip install playwright)"
if _why is None and not os.path.exists(CHROMIUM):
    _why = f"Debian's chromium is not installed at {CHROMIUM} (apt-get install chromium)"
pytestmark = pytest.mark.skipif(_why is not None, reason=_why or "")

CHROMIUM_ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-default-apps", "--disable-domain-reliability", "--no-first-run",
                 "--metrics-recording-only", "--disable-features=OptimizationHints,MediaRouter"]
PES_RGB = (230, 80, 60)          # telemetry.blueprint.STYLE["pes"]
REPO = Path(__file__).resolve().parents[1]


def _pes_pixels(png: Path) -> int:
    from matplotlib.image import imread
    im = (imread(png)[..., :3] * 255).astype(int)
    h, w, _ = im.shape
    region = im[int(0.06 * h):int(0.33 * h), 0:int(0.49 * w)]       # the PES view: top-left of the layout
    return int((np.abs(region - np.array(PES_RGB)).sum(axis=2) < 40).sum())



def loopback_page(p, url: str, blocked: list, on_console=None, viewport=(1400, 900)):
    """Headless Chromium on ``url`` at 1400 x 900 that may reach only this host (every other
    request aborted and kept in ``blocked``; ``on_console``: called with each console message):
    ``(browser, page)``."""
    browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    page = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]}).new_page()

    def route(rq):
        u = rq.request.url
        if u.startswith(("http://127.0.0.1", "ws://127.0.0.1", "blob:", "data:")):
            rq.continue_()
        else:
            blocked.append(u)
            rq.abort()
    page.route("**/*", route)
    if on_console is not None:
        page.on("console", on_console)
    page.goto(url)
    return browser, page


def shoot_until_drawn(page, shot, pixels: int, every_s: float, budget_s: float = 150.0) -> int:
    """Screenshot ``page`` into ``shot`` every ``every_s`` until its PES view has more than
    ``pixels`` PES-coloured pixels or ``budget_s`` passed: the last count."""
    t0, drawn = time.monotonic(), 0
    while time.monotonic() - t0 < budget_s:
        time.sleep(every_s)
        try:
            page.screenshot(path=str(shot), timeout=20_000)
        except Exception:            # the software rasteriser can lag behind: try again
            continue
        drawn = _pes_pixels(shot)
        if drawn > pixels:
            break
    return drawn


def keep_shot(shot) -> None:
    """A copy of the screenshot in out/telemetry/ (for a person to look at after the run)."""
    keep = REPO / "out" / "telemetry"
    keep.mkdir(parents=True, exist_ok=True)
    if shot.exists():
        shutil.copy(shot, keep / shot.name)

def test_live_web_viewer_shows_pes(tmp_path):
    from playwright.sync_api import sync_playwright

    from telemetry.recorder import RecorderProcess
    from telemetry.viewer import CSP, free_port

    port = free_port()
    rp = RecorderProcess(tmp_path / "live.rrd", serve=True, timeout_s=120, zenoh_args=["--zenoh-port", str(port)],
                         extra_args=["--linger", "600"], stderr=subprocess.DEVNULL)
    pubs = []
    try:
        ready = rp.wait_ready(60)
        url = ready["web_url"]
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.headers["Content-Security-Policy"] == CSP
            assert b"fonts.googleapis" not in r.read()
        pubs = [subprocess.Popen([sys.executable, "-m", "telemetry.synthetic", "--node", n, "--duration", "40",
                                  "--rate", "5000", "--speed", "0.5", "--zenoh-port", str(port)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for n in ("plant", "controller")]
        blocked = []
        with sync_playwright() as p:
            browser, page = loopback_page(p, url, blocked)
            shot = tmp_path / "live_view.png"
            t0 = time.monotonic()
            drawn = shoot_until_drawn(page, shot, 300, every_s=3)
            live = drawn > 300 and any(pp.poll() is None for pp in pubs)
            browser.close()
        keep_shot(shot)
        assert drawn > 300, f"PES not drawn after {time.monotonic() - t0:.0f} s ({drawn} PES pixels), see {shot}"
        assert live, "the PES view was drawn only after the run had ended"
        assert blocked == [], f"the web viewer tried to reach beyond 127.0.0.1: {blocked}"
    finally:
        for pp in pubs:
            if pp.poll() is None:
                pp.terminate()
                pp.wait(timeout=10)
        rep = rp.stop()
    assert rep is not None and rep["received_samples"] > 0


#: the demo's PES view spans the seek (2.6 mm): its track following is a line at the bottom,
#: about 200 PES-coloured pixels in the shot (the synthetic run's PES view draws thousands)
DEMO_PES_PIXELS = 100


def test_the_demo_in_the_web_viewer(tmp_path):
    """The README's picture: the demo (lockstep, its seek and track following) published to a
    recorder serving the web viewer on 127.0.0.1, the page shot after the run; kept as
    out/telemetry/demo_view.png (docs/results/demo_view.png is a copy of it)."""
    from playwright.sync_api import sync_playwright

    from telemetry.recorder import RecorderProcess
    from telemetry.viewer import free_port

    port = free_port()
    rp = RecorderProcess(tmp_path / "demo.rrd", serve=True, timeout_s=120, zenoh_args=["--zenoh-port", str(port)],
                         extra_args=["--linger", "600"], stderr=subprocess.DEVNULL)
    try:
        url = rp.wait_ready(60)["web_url"]
        assert url.startswith("http://127.0.0.1:")
        r = subprocess.run([sys.executable, "-m", "hdd_hil", "demo", "--mode", "lockstep", "--duration", "0.2",
                            "--no-record", "--telemetry", "--zenoh-port", str(port), "--out-dir", str(tmp_path)],
                           capture_output=True, text=True, timeout=300, cwd=REPO)
        assert r.returncode == 0, r.stderr[-2000:]
        blocked = []
        with sync_playwright() as p:
            browser, page = loopback_page(p, url, blocked)
            shot = tmp_path / "demo_view.png"
            t0 = time.monotonic()
            drawn = shoot_until_drawn(page, shot, DEMO_PES_PIXELS, every_s=5)
            if drawn > DEMO_PES_PIXELS:
                time.sleep(5)               # let the other views finish drawing
                page.screenshot(path=str(shot), timeout=20_000)
            browser.close()
        keep_shot(shot)
        assert drawn > DEMO_PES_PIXELS, f"the demo's PES not drawn after {time.monotonic() - t0:.0f} s, see {shot}"
        assert blocked == [], f"the web viewer tried to reach beyond 127.0.0.1: {blocked}"
    finally:
        rep = rp.stop()
    assert rep is not None and rep["received_samples"] > 0
