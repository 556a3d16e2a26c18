#!/usr/bin/env python3
"""Measure what the rerun web viewer asks for beyond this host, with and without the
project's 127.0.0.1 proxy (telemetry.viewer.WebViewer and its Content-Security-Policy).

    .venv/bin/python tools/viewer_requests.py [--seconds 40]

A short synthetic recording is served by ``rerun --serve-web --bind 127.0.0.1``; Debian's
headless Chromium (Playwright, no browser download) opens the viewer (1) directly on
rerun's own web port and (2) through the proxy. Every request to anything but 127.0.0.1 is
aborted by the page's router before it leaves the browser and listed here, and the
console's CSP refusals are counted. Nothing leaves the host in either case: the router
aborts, the policy refuses. The direct list is what the proxy must keep out; the proxied
list must be empty.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _recording(path: Path) -> None:
    from telemetry.viewer import analytics_off_in_process
    analytics_off_in_process()
    import numpy as np
    import rerun as rr
    rec = rr.RecordingStream("hdd-hil-viewer-requests")
    rec.save(str(path))
    t = np.arange(2000) / 2000.0
    rec.send_columns("/hdd/rig0/derived/nm/pes", indexes=[rr.TimeColumn("servo_time", duration=t)],
                     columns=rr.Scalars.columns(scalars=np.sin(2 * np.pi * 60 * t)))
    rec.flush()
    del rec


def _visit(url: str, seconds: float) -> tuple[list[str], int]:
    from playwright.sync_api import sync_playwright
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_telemetry_browser import loopback_page
    outside, refused = [], [0]
    with sync_playwright() as p:
        browser, _page = loopback_page(
            p, url, outside,
            on_console=lambda m: refused.__setitem__(0, refused[0] + ("Content Security Policy" in m.text)))
        time.sleep(seconds)
        browser.close()
    return outside, refused[0]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=40.0, help="time to let each page run (default 40)")
    args = ap.parse_args()
    from telemetry.viewer import LOCALHOST, WebViewer, free_port, rerun_env, rerun_executable, wait_port
    import rerun
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "r.rrd"
        _recording(rrd)
        grpc_port = free_port()
        server = subprocess.Popen([rerun_executable(), "--serve-grpc", "--bind", LOCALHOST, "--port", str(grpc_port),
                                   str(rrd)], env=rerun_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            if not wait_port(grpc_port, 30, proc=server):
                print("rerun --serve-grpc did not start")
                return 1
            grpc_url = f"rerun+http://{LOCALHOST}:{grpc_port}/proxy"
            with WebViewer(grpc_url) as wv:
                from urllib.parse import quote
                direct = f"http://{LOCALHOST}:{wv.internal_port}/?url={quote(grpc_url, safe='')}"
                print(f"rerun-sdk {rerun.__version__}")
                for name, url in (("direct (rerun --serve-web)", direct), ("through the proxy", wv.url)):
                    outside, refused = _visit(url, args.seconds)
                    print(f"{name}: {len(outside)} request(s) beyond 127.0.0.1 (aborted by the page router), "
                          f"{refused} CSP refusal(s) in the console")
                    for u in sorted(set(outside)):
                        print(f"    {outside.count(u)} x {u[:140]}")
        finally:
            server.terminate()
            server.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
